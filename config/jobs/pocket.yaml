# A pocket outline: a 300 x 300 mm square with 30 mm corner radii, cut at 50 mm/s,
# then a second pass with a sharp-cornered finishing slot at 20 mm/s. The lines and arcs
# join tangentially, so the tool slows only where the feed changes or at the corners.
machine: ../machine.yaml
strategy: global
start: [0.03, 0.40]
path:
  - line: {to: [0.27, 0.40], feed: 0.05}
  - arc:  {centre: [0.27, 0.43], end: [0.30, 0.43], direction: ccw, feed: 0.05}
  - line: {to: [0.30, 0.67], feed: 0.05}
  - arc:  {centre: [0.27, 0.67], sweep_deg: 90, feed: 0.05}
  - line: {to: [0.03, 0.70], feed: 0.05}
  - arc:  {centre: [0.03, 0.67], sweep_deg: 90, feed: 0.05}
  - line: {to: [0.00, 0.43], feed: 0.05}
  - arc:  {centre: [0.03, 0.43], end: [0.03, 0.40], feed: 0.05}
  # finishing slot: a sharp corner (exact stop), slower feed
  - line: {to: [0.15, 0.55], feed: 0.02}
  - line: {to: [0.25, 0.55], feed: 0.02}
