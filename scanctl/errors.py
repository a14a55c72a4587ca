"""Every exception a script using scanctl may catch, in one place.

- :class:`ConfigError` (a ``ValueError``): a config, job message or model file is wrong; it
  names the dotted field and the reason. The command lines exit 2.
- :class:`ServiceError` (a ``RuntimeError``): a daemon or plant did not answer or refused;
  :class:`NoReply` when nobody (allowed) answered at all. The command lines exit 3.
- :class:`DriverError` (a ``RuntimeError``) and its kinds :class:`DriverFault` (the backend is
  lost or faulted) and :class:`DriverTimeout` (it did not answer in time): a run faults on them.
"""

from drivers.base import DriverError, DriverFault, DriverLimit, DriverTimeout
from plant_sim.errors import ConfigError, NoReply, ServiceError

__all__ = ["ConfigError", "ServiceError", "NoReply", "DriverError", "DriverFault", "DriverTimeout",
           "DriverLimit"]
