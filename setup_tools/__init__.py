"""pinspect workstation tools: CAD model + grasp + cell -> part bundle, and the simulated cell."""
