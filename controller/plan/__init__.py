"""Planning: the time law along the path and the redundancy resolution, poses at every cycle."""
