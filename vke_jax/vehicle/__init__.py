"""The physics, shared by the true plant and the nonlinear deterministic design model."""

from .magic_formula import MagicFormulaParams as MagicFormulaParams
from .magic_formula import magic_formula_forces as magic_formula_forces
