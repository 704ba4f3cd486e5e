"""Models: the machine's kinematics and the paths on the work-piece, as maths (no files, no time)."""
