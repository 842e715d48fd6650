"""ur5-atgp: a Gaussian-process surrogate of robot forward kinematics under DH uncertainty.

The packages are the layers, bottom to top; each imports only those below it
(``tests/test_layers.py`` holds the rule):

- ``errors``: the one exception tree;
- ``domain``: kinematics, studies and robots, the sampler, deviation and Pf;
- ``files``: atomic writes, NPY/NPZ, data sets;
- ``learning``: preprocessing, features, the GP model, the active loop;
- ``scoring``: the one ``score()`` every entry point calls, and its outputs table;
- ``bundles``: the store on disk and loading a bundle;
- ``runs``: training, campaigns, label commands, score files, the cluster;
- ``analysis``: evaluation, reliability analysis, reports and figures;
- ``api``: the HTTP service;
- ``cli``: the ``atgp`` command line.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("ur5-atgp")  # pyproject.toml's, the one place the version is written
except PackageNotFoundError:  # a source tree run without being installed
    __version__ = "0+unknown"
