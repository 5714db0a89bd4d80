"""Formation control of robot teams (thesis §2.2-2.3): kinematics, graphs, HQP.

A pure library on numpy, scipy.sparse and osqp; built out in its own issue.
"""

__all__: list[str] = []
