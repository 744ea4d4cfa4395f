"""The frame path: from RGB, depth and K (and optional masks) to poses with their uncertainty.

``pipeline.PosePipeline`` runs it; ``checkpoint`` loads what it needs. Nothing here
imports ``model.offline`` (training, data, evaluation) or ROS.
"""
