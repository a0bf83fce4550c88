#include "common.h"

namespace sne {
void register_normals(py::module_& m) { (void)m; }
}  // namespace sne
