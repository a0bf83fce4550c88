#include "common.h"

namespace sne {
void register_cover(py::module_& m) { (void)m; }
}  // namespace sne
