"""Estimators: the generic EKF core and the LS, ND and kinematic estimators."""
