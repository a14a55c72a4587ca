"""scanctl: controller runtime for piezoelectric tube scanners.

The data path, one subpackage a stage::

    scanctl.config    job and scanner configs      (what to scan, what the instrument is)
    plant_sim         FE model -> ModalModel        (the design model; the simulated plant)
    scanctl.planning  job + model -> table          (flatness-based feedforward, paper §3)
    scanctl.feedback  control laws, loop check, gain design (paper §4)
    scanctl.runtime   table + driver -> results     (the fixed-period loop, results, Rerun)
    drivers           the driver interface and its backends (in-process, Zenoh SIL)
    scanctl.service   the scan-job daemon and its client over Zenoh
    scanctl.cli       the ``scanctl`` commands

A script::

    import scanctl
    job = scanctl.load_job("configs/jobs/paper-raster.yaml")
    scanner = scanctl.load_scanner("configs/scanner-sil.yaml")
    metrics = scanctl.run_job(scanctl.setup(job, scanner), scanctl.sim_driver)

Every name loads lazily, so ``import scanctl`` does not import Zenoh, Rerun or the FE code.
"""

from plant_sim.lazy import lazy_exports

__version__ = "0.1.0"

_EXPORTS = {
    # errors
    "ConfigError": "scanctl.errors", "ServiceError": "scanctl.errors", "DriverError": "scanctl.errors",
    "DriverFault": "scanctl.errors", "DriverTimeout": "scanctl.errors", "NoReply": "scanctl.errors",
    # config
    "Job": "scanctl.config.job", "load_job": "scanctl.config.job", "parse_job": "scanctl.config.job",
    "ScannerConfig": "scanctl.config.scanner", "load_scanner": "scanctl.config.scanner",
    "default_configs_dir": "scanctl.config.scanner",
    # models
    "ModalModel": "plant_sim.modal", "model_from": "plant_sim.cache",
    # planning
    "plan": "scanctl.planning.planner", "FeedforwardTable": "scanctl.planning.table",
    "load_table": "scanctl.planning.table",
    # feedback
    "ControllerSettings": "scanctl.config.controller", "check_loop": "scanctl.feedback.stability",
    "require_stable": "scanctl.feedback.stability",
    # runtime
    "ControlLoop": "scanctl.runtime.loop", "LoopSettings": "scanctl.config.loop",
    "RunSetup": "scanctl.runtime.run", "setup": "scanctl.runtime.run", "run_job": "scanctl.runtime.run",
    "sim_driver": "scanctl.runtime.run", "zenoh_driver": "scanctl.runtime.backends",
    "RerunTelemetry": "scanctl.runtime.telemetry",
    # drivers
    "Driver": "drivers.base", "SimDriver": "drivers.sim",
    # service
    "Client": "scanctl.service.client",
}
__all__ = ["__version__", *_EXPORTS]
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
