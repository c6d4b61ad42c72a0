"""fastadapt_ros: deploy fast-adapting (meta-RL) agents on ROS 2.

The runtime modules (belief encoder, policy, agent, checkpoint, wire format) are plain
PyTorch/NumPy and import without ROS; only ``policy_node`` needs rclpy.
"""
