#include "common.h"

namespace sne {
void register_graph(py::module_& m) { (void)m; }
}  // namespace sne
