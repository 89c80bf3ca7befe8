// An empty Python module: importing livip3d._C loads this library, whose static initializers
// register the livip3d operators with the dispatcher. Only the pip build compiles this file; the
// CMake build makes a plain library for torch.ops.load_library.
#include <Python.h>

extern "C" {
PyObject* PyInit__C(void) {
  static struct PyModuleDef module_def = {PyModuleDef_HEAD_INIT, "_C", nullptr, -1, nullptr};
  return PyModule_Create(&module_def);
}
}
