#include "common.h"

namespace sne {
void register_knn(py::module_& m) { (void)m; }
}  // namespace sne
