"""The ``torchvol`` command (:mod:`~torchvol.fit.cli`) and the fitting application: datasets
(:mod:`~torchvol.fit.dataset`), the fit (:mod:`~torchvol.fit.fitting`), its plan and warnings
(:mod:`~torchvol.fit.plan`, :mod:`~torchvol.fit.watch`), outputs and exports
(:mod:`~torchvol.fit.outputs`, :mod:`~torchvol.fit.export`), several processes
(:mod:`~torchvol.fit.distributed`) and the built-in demo (:mod:`~torchvol.fit.demo`). Imports the
layers below it; nothing below imports it."""
