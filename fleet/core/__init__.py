"""The core, pure numpy: the paper's formation mathematics, the unicycle and its integrator; no processes, sockets, clocks or logs."""
