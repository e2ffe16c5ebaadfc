"""Tools for testing the running graph from outside it (attack injection, observation).

Nothing here is imported by the nodes; it needs rclpy but no test framework.
"""
