"""Offline meta-training and evaluation of agents (``python -m training.meta_train``).

The trainers build on ``fastadapt_ros.agent.Agent`` and its checkpoint format, so what they
train is what ``policy_node`` runs.
"""
