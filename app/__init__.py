"""ur5-atgp: a Gaussian-process surrogate of UR5 forward kinematics under DH uncertainty.

The folders read as the architecture, arrows pointing one way (service → model →
kinematics): domain (``kinematics``, ``uncertainty``, ``reliability``), learning
(``preprocessing``, ``source_domain``, ``model``, ``active``, ``config``, ``train``),
store (``store``, ``bundle``), the shared scoring path (``scoring``), evaluation
(``report``, ``figures``), the command line (``cli``) and the service (``api``).
"""

__version__ = "0.1.0"
