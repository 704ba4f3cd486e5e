# The paper's case study: a circle of 0.8 m diameter centred at (0.1, 0.55) m on the
# table, done in 10 s (from rest to rest), with the redundancy resolved by the paper's
# method (per-point minimum of the Jacobian's condition number).
machine: ../machine.yaml
strategy: optimal
path:
  - circle: {centre: [0.1, 0.55], diameter: 0.8, duration: 10.0}
