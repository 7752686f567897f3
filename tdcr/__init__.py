"""The application: the ``tdcr`` command line and what it composes from the libraries below it
(firmware_bridge < controller < calibration, simulator): ``tdcr run``, ``calibrate``,
``doctor``, ``demo``, ``runs`` / ``report`` and, in ``experiments/``, the paper's protocol.

The only package allowed to import from all of them (docs/architecture.md).
"""
