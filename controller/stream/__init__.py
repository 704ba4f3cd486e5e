"""The setpoint stream: jerk-limited setpoints from a plan, their validation, and the stop ramp."""
