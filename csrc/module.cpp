// The private compiled module sne._core: hot loops only. One file per concept,
// each registered here. Python modules in sne/ hold the policy.
#include <pybind11/pybind11.h>

#include <thread>

#include "common.h"
#include "kdtree.h"

namespace sne {
void register_knn(py::module_& m);
void register_patches(py::module_& m);
void register_graph(py::module_& m);
void register_edge(py::module_& m);
void register_normals(py::module_& m);
void register_attention(py::module_& m);
void register_pointwise(py::module_& m);
void register_merge(py::module_& m);
void register_raycast(py::module_& m);
void register_orient(py::module_& m);
void register_dipole(py::module_& m);
void register_engine(py::module_& m);
}  // namespace sne

PYBIND11_MODULE(_core, m) {
  m.doc() = "sne compiled core (private): kd-tree kNN, patches, graphs, edge op, classical normals, attention, pointwise layer ops, merge, ray casting, orientation, dipole interactions, model inference engine";
  sne::register_knn(m);
  sne::register_patches(m);
  sne::register_graph(m);
  sne::register_edge(m);
  sne::register_normals(m);
  sne::register_attention(m);
  sne::register_pointwise(m);
  sne::register_merge(m);
  sne::register_raycast(m);
  sne::register_orient(m);
  sne::register_dipole(m);
  sne::register_engine(m);

  py::dict info;
  info["nanoflann_version"] = SNE_NANOFLANN_VERSION_STR;
  info["nanoflann_version_macro"] = NANOFLANN_VERSION;
  info["threads"] = SNE_THREADS_STR;
  info["hardware_concurrency"] = std::thread::hardware_concurrency();
  info["native_build"] = static_cast<bool>(SNE_NATIVE_BUILD);
  info["compiler"] = __VERSION__;
  m.attr("build_info") = info;
}
