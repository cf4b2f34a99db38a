"""Plant emulators: the quadruple-tank process and the quadrotor drone of the MIMO-APC paper.

``plant_emulators.models`` holds the physics (numpy/scipy only); ``plant_emulators.servers``
exposes a model over Modbus TCP and OPC UA so that the gateway can be tested against a plant
that speaks the protocols a PLC does.
"""

__all__: list[str] = []
