"""sim_bridge: meta-RL task distributions and the ROS 2 node that runs them.

Everything except ``sim_node`` imports without ROS.
"""
