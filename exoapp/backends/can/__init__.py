"""The CAN hardware backend (python-can): buses, the robot's protocols, the device emulator.

``layout`` resolves the config into buses and devices, ``load`` the bus-load arithmetic,
``protocol`` the MIT-mode framing of the AK80-64 and the joint modules, ``sensor_node.dbc`` the
sensor node's frames (decoded with cantools), ``backend`` the :class:`CanBackend`, ``emulator`` the
PyBullet-backed devices on the virtual interface. docs/can.md explains all of it.
"""
