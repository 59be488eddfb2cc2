"""Real robot cells: :class:`actors.robot.cell.RobotCell` speaks the bus contract of
``docs/robot-contract.md`` to a robot driver; :mod:`actors.robot.sim_driver` is a small simulated
driver that speaks exactly that contract (for tests, and as an example for driver authors)."""
