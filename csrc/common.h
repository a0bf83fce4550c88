// Array helpers shared by the binding files. Policy (conversion, messages that
// name the user's argument) lives in Python; these checks only keep C++ safe.
#pragma once
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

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

}  // namespace sne
