"""The formation mathematics of the paper, in pure numpy: no processes, sockets, clocks or logs."""
