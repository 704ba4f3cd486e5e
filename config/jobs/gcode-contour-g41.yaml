# The contour of gcode-slot.ngc given as the part's edge, cut by a 10 mm cutter with cutter
# radius compensation (G41): the program says where the part is, the job which tool cuts it.
machine: ../machine.yaml
strategy: optimal
gcode: {file: gcode-contour-g41.ngc, tools: {1: 0.010}}
