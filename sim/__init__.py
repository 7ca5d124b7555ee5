"""The SAPIEN world: robot, procedural articulated objects, camera, force sensing (issue: simulated world)."""
