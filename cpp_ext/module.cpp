// torchvol._C: the operator schemas and an (empty) Python module so that
// `import torchvol._C` loads the shared library and runs the registrations.
// Python wrappers call the ops through torch.ops.torchvol.<op> (torchvol/ops.py).
#include <Python.h>
#include <torch/library.h>

extern "C" {
PyObject* PyInit__C(void) {
  static struct PyModuleDef module_def = {
      PyModuleDef_HEAD_INIT, "_C", /*doc=*/nullptr, /*size=*/-1, /*methods=*/nullptr};
  return PyModule_Create(&module_def);
}
}

TORCH_LIBRARY(torchvol, m) {
  // Slab test of rays against one axis-aligned box. Returns the parametric
  // interval [t_near, t_far] of each ray inside the box, t_near clamped to 0
  // (rays starting inside), both 0 for rays that miss.
  m.def("ray_box_intersect(Tensor origins, Tensor directions, Tensor bounds) -> (Tensor, Tensor)");
}
