"""Selection controls for ``ours``: the shared tracker with a rule-based selector."""

from methods.controls.estimator import (
    GridSelect,
    MinEigSelect,
    OracleSelect,
    RandomSelect,
    ResponseSelect,
)

__all__ = ["GridSelect", "MinEigSelect", "OracleSelect", "RandomSelect", "ResponseSelect"]
