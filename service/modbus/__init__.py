"""The Modbus edge of the daemon: register map, handshake state machine, pymodbus servers, PLC client.

Only ``server`` and ``client`` import pymodbus (the `device` extra); ``registers``
and ``handshake`` are pure Python, so the inspection code and ``pinspect status``
never need it.
"""
