"""Models: the machine's kinematics and the paths on the work-piece, and the jerk-limited move along a path: maths, no files and no bus."""
