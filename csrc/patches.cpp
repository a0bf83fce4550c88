#include "common.h"

namespace sne {
void register_patches(py::module_& m) { (void)m; }
}  // namespace sne
