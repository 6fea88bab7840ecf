"""Operating a fleet: launch, router, processes, credentials, the operator's commands, preflight, graph, status."""
