"""Evaluation: metrics (MPJPE, FID, R-precision, MM-Dist, Diversity, MultiModality, codebook use),
physical plausibility, the text-motion evaluator (networks, its `inference.Evaluator` wrapper and
pure training steps) and the repeated evaluation protocol."""
