"""Vehicle parameters, motor model, the pymunk world and the analytic reference model."""
