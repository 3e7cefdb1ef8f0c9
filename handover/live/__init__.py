"""The live run of ``handover up``: the shared path, its topologies, the supervisor of its children,
the harness that watches it and the faults it injects."""
