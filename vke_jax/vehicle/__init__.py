"""The physics, shared by the true plant and the nonlinear deterministic design model."""
