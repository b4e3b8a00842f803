"""The closed loop in MuJoCo: the impedance controller at 1 kHz with a look-ahead planner in its nullspace.

One idea per module, in the order a run uses them:

* :mod:`.settings`: :class:`~.settings.RunSettings` (mode, rates, horizon, loop) and :class:`~.settings.FaultInjection`.
* :mod:`.targets`: the :class:`~.targets.Trajectory` interface sim reads, sampled once per run.
* :mod:`.scene`: the MuJoCo scene, its arm joints and motors, capsule pairs and the bar.
* :mod:`.planners`: the :class:`~.planners.Planner` interface: the LAC planner, fault injection;
  :mod:`.peers`: the mink peer.
* :mod:`.choice`: what runs: the planner and its solver (via :mod:`lac_casadi.codegen.registry`), the loop.
* :mod:`.plan`: q_d(t) between knots, its safety rate limit, and the velocity-continuous plan switch.
* :mod:`.schedule`: when the planner runs, when its plan takes effect, and its fallback.
* :mod:`.loops`: the Python and the compiled control loop behind one interface.
* :mod:`.metrics`: one accumulator of metrics.json's keys for both loops.
* :mod:`.notices`: notices, and the builds a run missed as records.
* :mod:`.simulate`: :func:`~.simulate.simulate`, which puts them together.
"""
