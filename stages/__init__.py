"""shapesil library, in rooms grouped by role (the code map: docs/architecture.md).

``geometry/`` pure maths (poses, camera model, superquadric, solids, rasterizer);
``formats/`` every file shapesil reads or writes, with their schemas in
``formats/schemas/``; at the top level one module per pipeline stage (``segment``,
``carve``, ``fit``, ``refine``, ``reconstruct``, ``evaluate``, ``grasp``, ``report``,
``batch``, ...); ``robot/`` the robot cell; ``sim/`` simulators and test equipment.
Imports point down: stages -> formats -> geometry; ``sim/`` may import the product,
never the reverse.
"""

__version__ = "0.1.0"
