"""The control law of Onat & Ozkan: the robot's dynamics (7)-(11) and actuator map, the kinematic controller (17),
the adaptive dynamic controller (18)-(28) with its identification models, cost (55) and dwell-time switching
(36)-(43), odometry of P_a, and the controller that runs them one step at a time (Fig. 2). (The bank of initial
models spread over the robot's uncertainty is a design-time tool of the harness: hil/bank.py, ``wmr-rt bank``.)
"""
