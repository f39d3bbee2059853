"""The renderer: where samples go (:mod:`~torchvol.march.placement`, the tracking structures of
:mod:`~torchvol.march.tracking`), the march over chunks of rays (:mod:`~torchvol.march.integrate`,
its building blocks in :mod:`~torchvol.march.functional`), the quadrature
(:mod:`~torchvol.march.quadrature`), the gradients of skipped intervals
(:mod:`~torchvol.march.skipped`), single scattering (:mod:`~torchvol.march.scattering`), the error
tolerance (:mod:`~torchvol.march.tolerance`), transmittance estimators
(:mod:`~torchvol.march.transmittance`) and :func:`~torchvol.march.render.render`. Imports only
:mod:`torchvol.core` and :mod:`torchvol.ops`."""
