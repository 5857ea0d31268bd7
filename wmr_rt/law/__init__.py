"""The control law of Onat & Ozkan: the kinematic controller (17), the adaptive dynamic controller (18)-(28), the bank
of identification models with its cost (55) and dwell-time switching (36)-(43), odometry of P_a, and the controller
that runs them one step at a time (Fig. 2).
"""
