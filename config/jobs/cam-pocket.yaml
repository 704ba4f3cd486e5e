# A CAM program as it comes (cam-pocket.ngc): two tools, spindle and coolant words, a ramped
# entry, fillets as arcs and as short lines, G64 blending. The part's origin is its pocket's
# centre; G54 puts it on the table. Tool events (M6, M3, M8, Z plunges, G4) are exact stops;
# M6 pauses the job for the tool change (resume goes on), the others are logged only.
machine: ../machine.yaml
strategy: optimal
start: [0.0, 0.0]                 # part coordinates: the first G0 runs from here
gcode:
  file: cam-pocket.ngc
  work_offsets: {G54: [0.16, 0.54]}
