"""The drives and the bus: the drive interface (interface.Drive, D88) and its families, chosen by ``[drive] protocol``
(family.make_drive): ODrive's CAN Simple protocol (0.5 and 0.6), the two wheels' command and feedback frames
(DriveIO), the frame I/O over python-can or a raw SocketCAN socket, and bring-up and shutdown; ODrive's ASCII protocol
over a serial port (ascii_drive).
"""
