"""pinspect device service: bundle + camera frame -> pose correction + pin verdict -> Modbus."""

__version__ = "0.1.0"
