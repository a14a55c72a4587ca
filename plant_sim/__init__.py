"""The plant: FE model of a piezoelectric tube assembly, its modal reduction, and the SIL plant.

The bottom of the stack; it imports nothing from ``drivers`` or ``scanctl``.

- :mod:`plant_sim.fe`: tube config, mesh, material, assembly, holder, FE solve (paper §2),
  beam-theory references.
- :mod:`plant_sim.modal`, :mod:`plant_sim.cache`, :mod:`plant_sim.files`: the modal model, its
  ``.npz`` file and the content-hashed model cache.
- :mod:`plant_sim.zoh`, :mod:`plant_sim.chain`: the exact ZOH discretisation and the simulated
  chain DAC → amplifier → tube → sensor → ADC that every simulated backend runs.
- :mod:`plant_sim.sil`: the SIL plant process on Zenoh and its wire protocol.
- the foundations every package builds on (they import nothing else of the project):
  :mod:`plant_sim.schema` the config machinery (declared sections, parsers, JSON Schema,
  :func:`~plant_sim.schema.to_builtins`), :mod:`plant_sim.errors` the errors,
  :mod:`plant_sim.files` file lookup (the shipped configs) and atomic writes,
  :mod:`plant_sim.lazy` lazy package exports, :mod:`plant_sim.progress` the logging set-up of the
  command lines.
"""

from plant_sim.lazy import lazy_exports

__version__ = "0.1.0"

_EXPORTS = {
    "ConfigError": "plant_sim.errors", "ServiceError": "plant_sim.errors",
    "ModalModel": "plant_sim.modal", "load_model": "plant_sim.modal",
    "model_from": "plant_sim.cache", "build_cached": "plant_sim.cache",
    "TubeConfig": "plant_sim.fe.tube_config", "load_tube_config": "plant_sim.fe.tube_config",
    "build_model": "plant_sim.fe.fem",
    "PlantChain": "plant_sim.chain", "SensorSettings": "plant_sim.chain", "DacSettings": "plant_sim.chain",
    "discretize": "plant_sim.zoh", "simulate": "plant_sim.zoh",
    "shipped_configs": "plant_sim.files",
}
__all__ = ["__version__", *_EXPORTS]
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
