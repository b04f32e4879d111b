// dsmc-pin's native bridge: Pinocchio's ABA and RNEA, callable from compiled kernels.
//
// Python holds the pinocchio.Model (the bindings' own object); dsmc_pin_native_model
// returns the address of the C++ model inside it (Boost.Python, the bindings' own
// converter registry), dsmc_pin_native_data_new makes a pinocchio::Data for it, and the
// numba kernels call dsmc_pin_native_aba / _rnea by symbol name on raw double arrays.
// The algorithms are the instances compiled in Pinocchio's own libpinocchio_default
// (PINOCCHIO_ENABLE_TEMPLATE_INSTANTIATION; see CRef below), the very code the Python
// bindings run, so a result is bit for bit the one pin.aba / pin.rnea returns
// (dsmc_pin/native/__init__.py checks this when it loads, and refuses the bridge
// otherwise).  The bridge reads the bindings' Model and Data, so it must be compiled
// with the wheel's memory layout: setup.py builds it for the baseline instruction set.
#include <cstdint>

#include <boost/python.hpp>

#include <pinocchio/algorithm/aba.hpp>
#include <pinocchio/algorithm/crba.hpp>
#include <pinocchio/algorithm/joint-configuration.hpp>
#include <pinocchio/algorithm/rnea.hpp>
#include <pinocchio/config.hpp>
#include <pinocchio/multibody.hpp>

namespace {
using Model = pinocchio::Model;
using Data = pinocchio::Data;
// Eigen::Ref is the argument type of the algorithms' explicit instances in
// libpinocchio_default (PINOCCHIO_ENABLE_TEMPLATE_INSTANTIATION): with it the calls below
// resolve to those instances, the code the bindings run, and nothing of Pinocchio's is
// compiled here (a Map argument would instantiate a second copy of ABA in this library).
using CRef = Eigen::Ref<const Eigen::VectorXd>;
using CMap = Eigen::Map<const Eigen::VectorXd>;
using Map = Eigen::Map<Eigen::VectorXd>;

// out (nv) = algo(model, data, q (nq), x (nv), y (nv)) on raw addresses from a kernel.
template <typename Algo>
void apply(std::intptr_t model, std::intptr_t data, std::intptr_t q, std::intptr_t x, std::intptr_t y,
           std::intptr_t out, Algo algo) {
  const Model& m = *reinterpret_cast<const Model*>(model);
  Data& d = *reinterpret_cast<Data*>(data);
  const CRef Q = CMap(reinterpret_cast<const double*>(q), m.nq);
  const CRef X = CMap(reinterpret_cast<const double*>(x), m.nv);
  const CRef Y = CMap(reinterpret_cast<const double*>(y), m.nv);
  Map(reinterpret_cast<double*>(out), m.nv) = algo(m, d, Q, X, Y);
}
}  // namespace

#define DSMC_PIN_EXPORT __attribute__((visibility("default")))

// Only these functions are exported (the library is built with -fvisibility=hidden):
// llvmlite loads it with its symbols global, so nothing else of it should be.
extern "C" {

// The Pinocchio version these headers are (compared with pinocchio.__version__ on load).
DSMC_PIN_EXPORT const char* dsmc_pin_native_version() { return PINOCCHIO_VERSION; }

// The C++ model held by a pinocchio.Model Python object, or null if it is not one.
// Called with the GIL held (ctypes.PyDLL).
DSMC_PIN_EXPORT void* dsmc_pin_native_model(PyObject* obj) {
  boost::python::extract<Model&> model(obj);
  if (!model.check()) return nullptr;
  return &model();
}

DSMC_PIN_EXPORT void* dsmc_pin_native_data_new(void* model) { return new Data(*static_cast<Model*>(model)); }

DSMC_PIN_EXPORT void dsmc_pin_native_data_free(void* data) { delete static_cast<Data*>(data); }

// out = ABA(q, v, tau), WORLD convention (the one the package uses everywhere).
DSMC_PIN_EXPORT void dsmc_pin_native_aba(std::intptr_t model, std::intptr_t data, std::intptr_t q, std::intptr_t v,
                         std::intptr_t tau, std::intptr_t out) {
  apply(model, data, q, v, tau, out,
        [](const Model& m, Data& d, const CRef& x, const CRef& y, const CRef& z) -> const Eigen::VectorXd& {
    return pinocchio::aba(m, d, x, y, z, pinocchio::Convention::WORLD);
  });
}

// out = RNEA(q, v, a).
DSMC_PIN_EXPORT void dsmc_pin_native_rnea(std::intptr_t model, std::intptr_t data, std::intptr_t q, std::intptr_t v,
                          std::intptr_t a, std::intptr_t out) {
  apply(model, data, q, v, a, out,
        [](const Model& m, Data& d, const CRef& x, const CRef& y, const CRef& z) -> const Eigen::VectorXd& {
    return pinocchio::rnea(m, d, x, y, z);
  });
}

// out (nv x nv, row-major, both triangles) = CRBA(q): the joint-space inertia M(q).
DSMC_PIN_EXPORT void dsmc_pin_native_crba(std::intptr_t model, std::intptr_t data, std::intptr_t q,
                                          std::intptr_t out) {
  const Model& m = *reinterpret_cast<const Model*>(model);
  Data& d = *reinterpret_cast<Data*>(data);
  const CRef Q = CMap(reinterpret_cast<const double*>(q), m.nq);
  pinocchio::crba(m, d, Q);
  d.M.triangularView<Eigen::StrictlyLower>() = d.M.transpose().triangularView<Eigen::StrictlyLower>();
  // row-major out == column-major M (symmetric)
  Eigen::Map<Eigen::MatrixXd>(reinterpret_cast<double*>(out), m.nv, m.nv) = d.M;
}

// out (nq) = q (+) v: Pinocchio's integrate (the configuration manifold's exponential).
DSMC_PIN_EXPORT void dsmc_pin_native_integrate(std::intptr_t model, std::intptr_t q, std::intptr_t v,
                                               std::intptr_t out) {
  const Model& m = *reinterpret_cast<const Model*>(model);
  const CRef Q = CMap(reinterpret_cast<const double*>(q), m.nq);
  const CRef V = CMap(reinterpret_cast<const double*>(v), m.nv);
  Map O(reinterpret_cast<double*>(out), m.nq);
  pinocchio::integrate(m, Q, V, O);
}

// out (nv x nv, row-major) = d(q (+) v)/dv: Pinocchio's dIntegrate with respect to v.
DSMC_PIN_EXPORT void dsmc_pin_native_dintegrate(std::intptr_t model, std::intptr_t q, std::intptr_t v,
                                                std::intptr_t out) {
  const Model& m = *reinterpret_cast<const Model*>(model);
  const CRef Q = CMap(reinterpret_cast<const double*>(q), m.nq);
  const CRef V = CMap(reinterpret_cast<const double*>(v), m.nv);
  Eigen::MatrixXd J = Eigen::MatrixXd::Zero(m.nv, m.nv);
  pinocchio::dIntegrate(m, Q, V, J, pinocchio::ARG1);
  Eigen::Map<Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>>(
      reinterpret_cast<double*>(out), m.nv, m.nv) = J;
}

}  // extern "C"
