"""The edge server: ``core.ServerCore`` (alignment by frame id, deadline, per-version decoding,
SNR estimation) and ``main.run_server`` (the ``edge-emu server`` process on Zenoh)."""
