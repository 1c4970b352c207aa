"""ofbench: optical-flow velocity estimation benchmark for quadrotors.

Data flow: log (:mod:`bench.logio`) -> estimator (:mod:`bench.estimator`) -> velocity
measurement -> fusion -> metrics -> report.
"""

__version__ = "0.1.0"
