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

from typing import Any


def __getattr__(name: str) -> Any:
    # The version is read from the installed metadata when asked for (the service asks):
    # importlib.metadata costs 30 ms of every command's start that does not need it.
    if name != "__version__":
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    from importlib.metadata import PackageNotFoundError, version

    try:
        found = version("ur5-atgp")  # pyproject.toml's, the one place the version is written
    except PackageNotFoundError:  # a source tree run without being installed
        found = "0+unknown"
    globals()["__version__"] = found
    return found
