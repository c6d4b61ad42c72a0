"""Offline meta-training and evaluation of agents (``python -m training.meta_train``).

Not written yet: the trainer builds on ``fastadapt_ros.agent.Agent.step`` and the checkpoint
format, so what it trains is what ``policy_node`` runs.
"""
