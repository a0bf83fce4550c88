// Array helpers shared by the binding files. Policy (conversion, messages that
// name the user's argument) lives in Python; these checks only keep C++ safe.
#pragma once
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <cmath>
#include <cstdint>
#include <stdexcept>
#include <string>

namespace py = pybind11;

namespace sne {

using farray = py::array_t<float, py::array::c_style | py::array::forcecast>;
using darray = py::array_t<double, py::array::c_style | py::array::forcecast>;
using iarray = py::array_t<int64_t, py::array::c_style | py::array::forcecast>;

inline void require_shape(const py::array& a, const char* name, std::initializer_list<py::ssize_t> shape) {
  // -1 in `shape` means any extent.
  if (static_cast<size_t>(a.ndim()) != shape.size())
    throw std::invalid_argument(std::string(name) + ": expected " + std::to_string(shape.size()) +
                                " dimensions, got " + std::to_string(a.ndim()));
  size_t i = 0;
  for (auto s : shape) {
    if (s >= 0 && a.shape(i) != s)
      throw std::invalid_argument(std::string(name) + ": dimension " + std::to_string(i) + " must be " +
                                  std::to_string(s) + ", got " + std::to_string(a.shape(i)));
    ++i;
  }
}

// Points and queries are indexed with uint32 inside the kd-tree and Morton orders.
constexpr size_t kMaxPoints = 0xFFFFFFFEu;

// Largest |coordinate| the kernels accept: squared distances of points this far
// apart (3 * (2e18)^2 ~ 1.2e37) still fit in float32. Beyond it distances overflow
// to inf, and a k-NN search could then not fill its result slots. Python brings
// every cloud into a unit box first (sne/_validate.py), so only direct callers of
// _core can hit this.
constexpr float kMaxCoordinate = 1e18f;

inline void require_coordinates(const float* p, size_t n, const char* name) {
  if (n > kMaxPoints)
    throw std::invalid_argument(std::string(name) + ": " + std::to_string(n) +
                                " points exceed the 32-bit index limit (" + std::to_string(kMaxPoints) + ")");
  for (size_t i = 0; i < 3 * n; ++i)
    if (!(std::fabs(p[i]) <= kMaxCoordinate))
      throw std::invalid_argument(std::string(name) + ": coordinate " + std::to_string(i / 3) +
                                  " is NaN, inf or beyond 1e18 in magnitude; bring the cloud into a "
                                  "unit box first (sne's Python API does)");
}

}  // namespace sne
