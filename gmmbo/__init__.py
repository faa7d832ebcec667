"""gmmbo: Bayesian optimisation as a service for Gaussian-mixture-model robot policies.

The distribution installs one top-level package, ``gmmbo``, with four parts (in the source
tree they are the folders at the top of the repository; ``gmmbo/`` links to them):

* ``gmmbo.client``: the wire schema, the HTTP clients and ``Study`` (the SDK;
  ``pip install gmmbo`` needs pydantic, httpx and rich only);
* ``gmmbo.commands``: the ``gmmbo`` command and the programs built on the SDK;
* ``gmmbo.service``: the ask/tell service (``pip install 'gmmbo[service]'``);
* ``gmmbo.simulator``: the planar arm that rolls out policies (``pip install 'gmmbo[sim]'``).
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("gmmbo")
except PackageNotFoundError:  # a source tree that was never installed
    __version__ = "0+unknown"
