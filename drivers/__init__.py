"""The driver interface between the control loop and a scanner, and its backends.

:mod:`.base` (the interface: ``open``/``prepare``/``read``/``write``/``close``, the clamp, the
errors), :mod:`.sim` (the in-process plant), :mod:`.zenoh_driver` (a plant process over Zenoh)
and :mod:`.zenoh_embedded` (starts that process for a run). Hardware backends go beside them.
``drivers`` imports from :mod:`plant_sim` and never from ``scanctl``.
"""

from plant_sim.lazy import lazy_exports

_EXPORTS = {
    "Driver": "drivers.base", "DriverError": "drivers.base", "DriverFault": "drivers.base",
    "DriverTimeout": "drivers.base", "DriverLimit": "drivers.base", "Channel": "drivers.base",
    "ChannelInfo": "drivers.base", "SimDriver": "drivers.sim", "ZenohDriver": "drivers.zenoh_driver",
}
__all__ = list(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
