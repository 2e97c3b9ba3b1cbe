"""Cell calibration: camera intrinsics and the camera's pose relative to the robot (eye-to-hand), into the cell file.

Workflow (see ``pinspect-setup calibrate --help``)::

    pinspect-setup calibrate intrinsics cap/*.png --board SPEC -o camera.yaml --cell cell.yaml
    pinspect-setup calibrate hand-eye --cell cell.yaml --poses cap/poses.csv cap/*.png --board SPEC

Modules: ``board`` (spec, geometry, detection), ``intrinsics``, ``hand_eye``
(robot pose files, solvers), ``cell_file`` (atomic writes into the cell),
``synthetic`` (exact renders of board views for tests and benchmarks).
"""
