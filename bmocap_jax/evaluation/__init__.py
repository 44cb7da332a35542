"""Evaluation: metrics (MPJPE, FID, R-precision, MM-Dist, Diversity, MultiModality, codebook use),
physical plausibility, the text-motion evaluator networks and the repeated evaluation protocol."""
