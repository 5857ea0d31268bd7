"""The control law of Onat & Ozkan: the robot's dynamics (7)-(11) and actuator map, the kinematic controller (17),
the adaptive dynamic controller (18)-(28) with its identification models, cost (55) and dwell-time switching
(36)-(43), the bank of initial models spread over the robot's uncertainty (``wmr-rt bank``), odometry of P_a, and the
controller that runs them one step at a time (Fig. 2).
"""
