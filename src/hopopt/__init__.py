"""hopopt: the Pro-OMEGA2 propeller-assisted 3D hopping robot, its HFA controller and baselines.

Data flows one way: params -> models -> (hfa | mpc) -> sim -> log -> analysis -> studies.
"""

__version__ = "0.1.0"
