"""3D RANSAC translation voting: a CUDA kernel and a vectorised torch fallback.

``from voting_cuda import ransac_vote``. Never imports rclpy. See
voting_cuda/ransac.py for the exact semantics, shared by both backends.
"""

from .ransac import VoteResult, ransac_vote

__all__ = ["VoteResult", "ransac_vote"]
