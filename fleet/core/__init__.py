"""The core, pure numpy: the paper's formation mathematics, the unicycle and its integrator,
angles, the safety filter, clock synchronisation; no processes, sockets, clocks or logs."""
