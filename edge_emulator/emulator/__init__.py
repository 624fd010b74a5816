"""What the emulator's processes share and ``edge-emu up``: process runtime and status messages
(``common``), the rollout's version manager (``versioning``), the replayed target stream
(``stream``), Zenoh helpers (``net``), child processes (``procs``), the observer (``monitor``)
and the orchestration of a whole system on one machine (``up``).

Key-expression space (all under ``edge/<system>``; the transport's table plus ``status``):

=======================================  ==============  ================================
key                                      publisher       subscribers
=======================================  ==============  ================================
``device/<k>/features``                  device k        server (and observers)
``device/<k>/offer``                     device k        adapter
``server/predictions``                   server          ``up`` / observers
``server/snr``                           server          adapter, ``up``
``rollout/<v>/device/<k>``               adapter         device k
``rollout/<v>/server``                   adapter         server
``rollout/commit``                       adapter         devices, server
``rollout/**`` (queryable)               adapter         parties that start late (``get``)
``adapter/status``                       adapter         devices, ``up``
``status/<role>/<id>``                   every process   adapter (rollout acks), ``up``
``alive/<role>/<id>`` (liveliness)       every process   server, devices, adapter, ``up``
=======================================  ==============  ================================
"""
