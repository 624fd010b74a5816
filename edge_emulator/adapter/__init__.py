"""The adaptation service: ``store.OfferStore`` (durable collection of unlabeled target
features), ``dasein.adapt_system`` (DASEIN step 1 + step 2 on in-memory features),
``core.AdapterCore`` (collection, adaptation, signed versioned rollout, persisted state) and
``main.run_adapter`` (the ``edge-emu adapter`` process on Zenoh)."""
