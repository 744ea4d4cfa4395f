"""Making and scoring checkpoints: BOP data, synthetic scenes, training, metrics, evaluation.

Built on ``model.inference``; never imported by it or by ``pose_node``.
"""
