"""KRATOS processes of this package, loaded by KRATOS from ``ProjectParameters.json``.

Each module has the ``Factory(settings, model)`` that KRATOS's process factory calls; the deck names them
by ``python_module`` alone (``dampm_kratos.kratos.processes.<name>``), since KRATOS prefixes any
``kratos_module`` with ``KratosMultiphysics.``. They run inside the child process of ``dampm kratos-run``,
with the deck folder as working directory, and only import numpy, meshio and KRATOS.

- :mod:`.set_material_point_state` — each material point's velocity, mass, volume and position from
  ``state/points.npy`` (ExecuteBeforeSolutionLoop).
- :mod:`.impact_force` — force on the barrier every step, from the points' stresses at the barrier nodes
  and from the change of the points' momentum (``run/force.csv``).
- :mod:`.point_output` — ParaView series of the points (``run/points/*.vtu`` + ``points.pvd``), the
  start state read back from KRATOS, mass and point accounting, barrier crossings.
"""
