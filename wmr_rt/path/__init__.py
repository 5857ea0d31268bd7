"""The reference of P_a: the built-in trajectories (figure-eight, circle, line), a path from the user's file (waypoints
through a spline), and a live reference streamed over UDP.
"""
