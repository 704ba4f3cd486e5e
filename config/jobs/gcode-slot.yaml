# A slot and a contour given as G-code (gcode-slot.ngc, mm), planned with the paper's
# redundancy resolution. The job has no start: the program's first G0 sets it.
machine: ../machine.yaml
strategy: optimal
gcode: {file: gcode-slot.ngc}
