"""Fourier phase correlation (Kuglin-Hines, Foroosh sub-pixel): the frequency-domain
baseline (thesis 3.7, 1.7.4)."""

from methods.fpc.estimator import PhaseCorrelationEstimator
from methods.fpc.phasecorr import phase_correlate

__all__ = ["PhaseCorrelationEstimator", "phase_correlate"]
