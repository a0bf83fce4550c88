#include "common.h"

namespace sne {
void register_edge(py::module_& m) { (void)m; }
}  // namespace sne
