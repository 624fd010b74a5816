"""Device k of the emulator: ``core.DeviceCore`` (view -> E_SRE -> E_CCE^k -> link -> envelope,
weight updates) and ``main.run_device`` (the ``edge-emu device`` process on Zenoh)."""
