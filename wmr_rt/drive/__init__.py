"""The drives and the bus: ODrive's CAN Simple protocol (0.5 and 0.6), the two wheels' command and feedback frames
(DriveIO), the frame I/O over python-can or a raw SocketCAN socket, and bring-up and shutdown.
"""
