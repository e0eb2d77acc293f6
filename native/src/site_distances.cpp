// The plant's self-collision distances of every I/O tick in one call (shared/robot/collision.py,
// SiteDistances, is the NumPy reference and says what they are): per group, the smallest signed
// distance |p_a - p_b| - r_a - r_b of its sphere pairs, and the simple model's foot-plane distance
// min over the right heel and toe of (p - p_lf) . (-y_lf), from MuJoCo's site_xpos, xpos and xmat.
#include <nanobind/nanobind.h>
#include <nanobind/ndarray.h>
#include <nanobind/eigen/dense.h>

#include <Eigen/Dense>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <stdexcept>
#include <string>
#include <vector>

namespace nb = nanobind;

namespace {

using Index1 = nb::ndarray<const int64_t, nb::ndim<1>, nb::c_contig, nb::device::cpu>;
using Real1 = nb::ndarray<const double, nb::ndim<1>, nb::c_contig, nb::device::cpu>;
using Real2 = nb::ndarray<const double, nb::ndim<2>, nb::c_contig, nb::device::cpu>;

std::vector<int64_t> copy_index(const Index1& a) { return std::vector<int64_t>(a.data(), a.data() + a.shape(0)); }

class SiteDistances {
 public:
  std::vector<int64_t> a, b, starts, right;
  std::vector<double> r;
  int64_t left_foot, n_site, n_body;

  SiteDistances(const Index1& a_, const Index1& b_, const Real1& r_, const Index1& starts_, const Index1& right_,
                int64_t left_foot_, int64_t n_site_, int64_t n_body_)
      : a(copy_index(a_)), b(copy_index(b_)), starts(copy_index(starts_)), right(copy_index(right_)),
        r(r_.data(), r_.data() + r_.shape(0)), left_foot(left_foot_), n_site(n_site_), n_body(n_body_) {
    const size_t n = a.size();
    if (b.size() != n || r.size() != n) throw std::invalid_argument("SiteDistances: a, b and r must have the same length");
    if (starts.empty() || starts[0] != 0) throw std::invalid_argument("SiteDistances: starts must begin with 0");
    for (size_t g = 1; g < starts.size(); ++g)
      if (starts[g] <= starts[g - 1] || starts[g] >= (int64_t)n)
        throw std::invalid_argument("SiteDistances: starts must increase and stay below the number of pairs");
    for (size_t i = 0; i < n; ++i)
      if (a[i] < 0 || a[i] >= n_site || b[i] < 0 || b[i] >= n_site)
        throw std::invalid_argument("SiteDistances: site index out of range at pair " + std::to_string(i));
    for (int64_t s : right)
      if (s < 0 || s >= n_site) throw std::invalid_argument("SiteDistances: right-foot site index out of range");
    if (right.empty()) throw std::invalid_argument("SiteDistances: no right-foot sites");
    if (left_foot < 0 || left_foot >= n_body) throw std::invalid_argument("SiteDistances: left foot body out of range");
  }

  Eigen::VectorXd values(const Real2& site_xpos, const Real2& xpos, const Real2& xmat) const {
    if (site_xpos.shape(0) != (size_t)n_site || site_xpos.shape(1) != 3 || xpos.shape(0) != (size_t)n_body ||
        xpos.shape(1) != 3 || xmat.shape(0) != (size_t)n_body || xmat.shape(1) != 9)
      throw std::invalid_argument("SiteDistances.values: expected site_xpos (" + std::to_string(n_site) +
                                  ", 3), xpos (" + std::to_string(n_body) + ", 3), xmat (" +
                                  std::to_string(n_body) + ", 9)");
    const double* s = site_xpos.data();
    const size_t ng = starts.size();
    Eigen::VectorXd out(ng + 1);
    for (size_t g = 0; g < ng; ++g) {
      const int64_t end = g + 1 < ng ? starts[g + 1] : (int64_t)a.size();
      double best = std::numeric_limits<double>::infinity();
      for (int64_t i = starts[g]; i < end; ++i) {
        const double* pa = s + 3 * a[i];
        const double* pb = s + 3 * b[i];
        const double dx = pa[0] - pb[0], dy = pa[1] - pb[1], dz = pa[2] - pb[2];
        best = std::min(best, std::sqrt(dx * dx + dy * dy + dz * dz) - r[i]);
      }
      out[g] = best;
    }
    const double* p0 = xpos.data() + 3 * left_foot;
    const double* R = xmat.data() + 9 * left_foot;      // row-major: the y axis is column 1
    const double nx = -R[1], ny = -R[4], nz = -R[7];
    double best = std::numeric_limits<double>::infinity();
    for (int64_t k : right) {
      const double* p = s + 3 * k;
      best = std::min(best, (p[0] - p0[0]) * nx + (p[1] - p0[1]) * ny + (p[2] - p0[2]) * nz);
    }
    out[ng] = best;
    return out;
  }
};

}  // namespace

void bind_site_distances(nb::module_& mod) {
  nb::class_<SiteDistances>(mod, "SiteDistances",
                            "The smallest signed distance per group of sphere pairs and the foot-plane distance "
                            "from MuJoCo's site_xpos, xpos, xmat (shared/robot/collision.py has the NumPy reference).")
      .def(nb::init<const Index1&, const Index1&, const Real1&, const Index1&, const Index1&, int64_t, int64_t, int64_t>(),
           nb::arg("a"), nb::arg("b"), nb::arg("r"), nb::arg("starts"), nb::arg("right"), nb::arg("left_foot"),
           nb::arg("n_site"), nb::arg("n_body"))
      .def("values", &SiteDistances::values, nb::arg("site_xpos"), nb::arg("xpos"), nb::arg("xmat"));
}
