"""Frame to verdict: sub-pixel edges, the constrained 3-DOF matcher, the pin checks (``pins/``),
one inspection (``pipeline``) and its frozen result."""
