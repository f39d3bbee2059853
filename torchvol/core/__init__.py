"""The objects a render is made of: rays and cameras (:mod:`~torchvol.core.rays`,
:mod:`~torchvol.core.cameras`), lights and phase functions (:mod:`~torchvol.core.lights`,
:mod:`~torchvol.core.phase`), the medium protocol (:mod:`~torchvol.core.medium`) and the dense
grid (:mod:`~torchvol.core.grid`), with the argument checks (:mod:`~torchvol.core.checks`) and
atomic file writes (:mod:`~torchvol.core.io`) they share. Imports only :mod:`torchvol.ops`."""
