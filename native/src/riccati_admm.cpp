// ADMM (OSQP's splitting) for stagewise optimal-control QPs with the x-update solved by a Riccati
// recursion. Same algorithm, layout and conventions as services/planner/qp/admm_riccati.py (the
// NumPy reference); see that module's docstring for the equations.
//
// Layout: w = [x_0, u_0, x_1, u_1, ..., x_N]; stage rows s_k = S_k w_k (S_k = [C_k D_k], S_N = C_N),
// concatenated over k = 0..N. factor() depends on H, A, B, S, rho (per row) and sigma only; solve()
// runs a fixed number of iterations, each a backward pass on vectors and a forward pass.
#include <nanobind/nanobind.h>
#include <nanobind/eigen/dense.h>
#include <nanobind/stl/vector.h>
#include <nanobind/stl/string.h>
#include <nanobind/stl/tuple.h>

#include <Eigen/Dense>

#include <algorithm>
#include <cmath>
#include <stdexcept>
#include <string>
#include <vector>

namespace nb = nanobind;
using Eigen::MatrixXd;
using Eigen::VectorXd;

namespace {

using Vec = Eigen::Ref<const VectorXd>;

class RiccatiAdmm {
 public:
  int N = 0, nx = 0;
  std::vector<int> nu, m, woff, roff;   // per stage sizes and offsets into w and the rows
  int n_w = 0, n_rows = 0;
  double sigma = 1e-6;
  bool factored = false;

  std::vector<MatrixXd> A, B, S, H, P, K, L;   // L: lower Cholesky factor of Quu_k
  VectorXd rho;

  // work
  std::vector<VectorXd> kff, Pc;
  VectorXd g, t, wt, zt, zr, w, y, z, s, p, qu, lam, tmp;

  RiccatiAdmm(int N_, int nx_, std::vector<int> nu_, std::vector<int> m_)
      : N(N_), nx(nx_), nu(std::move(nu_)), m(std::move(m_)) {
    if (N < 1 || nx < 1) throw std::invalid_argument("N >= 1 and nx >= 1 required");
    if ((int)nu.size() != N) throw std::invalid_argument("len(nu) must be N");
    if ((int)m.size() != N + 1) throw std::invalid_argument("len(m) must be N + 1");
    woff.resize(N + 2);
    roff.resize(N + 2);
    woff[0] = 0;
    roff[0] = 0;
    for (int k = 0; k <= N; ++k) {
      woff[k + 1] = woff[k] + nx + (k < N ? nu[k] : 0);
      roff[k + 1] = roff[k] + m[k];
    }
    n_w = woff[N + 1];
    n_rows = roff[N + 1];
    kff.resize(N);
    Pc.resize(N);
    for (int k = 0; k < N; ++k) {
      kff[k].resize(nu[k]);
      Pc[k].resize(nx);
    }
    g.resize(n_w); wt.resize(n_w); w.resize(n_w); tmp.resize(n_w);
    t.resize(n_rows); zt.resize(n_rows); zr.resize(n_rows); y.resize(n_rows); z.resize(n_rows);
    s.resize(nx); p.resize(nx); lam.resize(nx);
  }

  int ns(int k) const { return nx + (k < N ? nu[k] : 0); }

  void factor(const std::vector<MatrixXd>& A_, const std::vector<MatrixXd>& B_,
              const std::vector<MatrixXd>& S_, const std::vector<MatrixXd>& H_, const Vec& rho_,
              double sigma_) {
    if ((int)A_.size() != N || (int)B_.size() != N || (int)S_.size() != N + 1 || (int)H_.size() != N + 1)
      throw std::invalid_argument("factor: list lengths must be N, N, N+1, N+1");
    if (rho_.size() != n_rows) throw std::invalid_argument("factor: rho must have n_rows entries");
    for (int k = 0; k <= N; ++k) {
      if (S_[k].rows() != m[k] || S_[k].cols() != ns(k) || H_[k].rows() != ns(k) || H_[k].cols() != ns(k))
        throw std::invalid_argument("factor: stage " + std::to_string(k) + " has wrong S or H shape");
      if (k < N && (A_[k].rows() != nx || A_[k].cols() != nx || B_[k].rows() != nx || B_[k].cols() != nu[k]))
        throw std::invalid_argument("factor: stage " + std::to_string(k) + " has wrong A or B shape");
    }
    A = A_; B = B_; S = S_; H = H_;
    rho = rho_;
    sigma = sigma_;
    P.assign(N + 1, MatrixXd());
    K.assign(N, MatrixXd());
    L.assign(N, MatrixXd());
    auto Q = [&](int k) {
      MatrixXd q = H[k];
      q.diagonal().array() += sigma;
      const auto R = rho.segment(roff[k], m[k]);
      q.noalias() += S[k].transpose() * R.asDiagonal() * S[k];
      return q;
    };
    MatrixXd QN = Q(N);
    P[N] = 0.5 * (QN + QN.transpose());
    MatrixXd PA, PB, Quu, Qux, Qxx;
    for (int k = N - 1; k >= 0; --k) {
      const MatrixXd Qk = Q(k);
      const MatrixXd& Pn = P[k + 1];
      const int nuk = nu[k];
      PA.noalias() = Pn * A[k];
      PB.noalias() = Pn * B[k];
      Quu = Qk.bottomRightCorner(nuk, nuk);
      Quu.noalias() += B[k].transpose() * PB;
      Qux = Qk.bottomLeftCorner(nuk, nx);
      Qux.noalias() += B[k].transpose() * PA;
      Qxx = Qk.topLeftCorner(nx, nx);
      Qxx.noalias() += A[k].transpose() * PA;
      if (nuk > 0) {
        Eigen::LLT<MatrixXd> llt(Quu);
        if (llt.info() != Eigen::Success) throw std::runtime_error("factor: Quu not positive definite");
        L[k] = llt.matrixL();
        K[k] = -llt.solve(Qux);
        Qxx.noalias() += Qux.transpose() * K[k];
      } else {
        L[k].resize(0, 0);
        K[k].resize(0, nx);
      }
      P[k] = 0.5 * (Qxx + Qxx.transpose());
    }
    factored = true;
  }

  // w = argmin 1/2 w^T Q w + g^T w s.t. dynamics (g in this->g), result into out
  void solve_x(const Vec& x0, const Vec& c, VectorXd& out) {
    p = g.segment(woff[N], nx);
    for (int k = N - 1; k >= 0; --k) {
      const int o = woff[k], nuk = nu[k];
      s = p + Pc[k];
      auto& kk = kff[k];
      if (nuk > 0) {
        kk = g.segment(o + nx, nuk);
        kk.noalias() += B[k].transpose() * s;                         // q_u
        if (k > 0) {
          p = g.segment(o, nx);
          p.noalias() += A[k].transpose() * s;
          p.noalias() += K[k].transpose() * kk;
        }
        L[k].triangularView<Eigen::Lower>().solveInPlace(kk);
        L[k].transpose().triangularView<Eigen::Upper>().solveInPlace(kk);
        kk = -kk;
      } else if (k > 0) {
        p = g.segment(o, nx);
        p.noalias() += A[k].transpose() * s;
      }
    }
    out.segment(0, nx) = x0;
    for (int k = 0; k < N; ++k) {
      const int o = woff[k], nuk = nu[k];
      auto x = out.segment(o, nx);
      auto xn = out.segment(woff[k + 1], nx);
      if (nuk > 0) {
        auto u = out.segment(o + nx, nuk);
        u = kff[k];
        u.noalias() += K[k] * x;
        xn = c.segment(k * nx, nx);
        xn.noalias() += A[k] * x;
        xn.noalias() += B[k] * u;
      } else {
        xn = c.segment(k * nx, nx);
        xn.noalias() += A[k] * x;
      }
    }
  }

  void stage_values(const VectorXd& ww, VectorXd& out) const {
    for (int k = 0; k <= N; ++k)
      if (m[k] > 0) out.segment(roff[k], m[k]).noalias() = S[k] * ww.segment(woff[k], ns(k));
  }

  double dynamics_res(const Vec& x0, const Vec& c, const VectorXd& ww) {
    double r = (ww.segment(0, nx) - x0).cwiseAbs().maxCoeff();
    for (int k = 0; k < N; ++k) {
      s = c.segment(k * nx, nx) - ww.segment(woff[k + 1], nx);
      s.noalias() += A[k] * ww.segment(woff[k], nx);
      if (nu[k] > 0) s.noalias() += B[k] * ww.segment(woff[k] + nx, nu[k]);
      r = std::max(r, s.cwiseAbs().maxCoeff());
    }
    return r;
  }

  double primal_res(const VectorXd& ww, const VectorXd& zz) {
    if (n_rows == 0) return 0.0;
    stage_values(ww, zr);
    return (zr - zz).cwiseAbs().maxCoeff();
  }

  // reduced gradient of the Lagrangian in the inputs (costates eliminated), inf-norm
  double dual_res(const Vec& h, const VectorXd& ww, const VectorXd& yy) {
    for (int k = 0; k <= N; ++k) {
      auto gk = tmp.segment(woff[k], ns(k));
      gk = h.segment(woff[k], ns(k));
      gk.noalias() += H[k] * ww.segment(woff[k], ns(k));
      if (m[k] > 0) gk.noalias() += S[k].transpose() * yy.segment(roff[k], m[k]);
    }
    lam = tmp.segment(woff[N], nx);
    double r = 0.0;
    for (int k = N - 1; k >= 0; --k) {
      if (nu[k] > 0) {
        VectorXd ru = tmp.segment(woff[k] + nx, nu[k]);
        ru.noalias() += B[k].transpose() * lam;
        r = std::max(r, ru.cwiseAbs().maxCoeff());
      }
      s = tmp.segment(woff[k], nx);
      s.noalias() += A[k].transpose() * lam;
      lam = s;
    }
    return r;
  }

  // returns (w, y, z, history (iters x 3: primal, dual, dynamics; empty unless record), primal, dual, dynamics)
  std::tuple<VectorXd, VectorXd, VectorXd, MatrixXd, double, double, double> solve(
      const Vec& x0, const Vec& c, const Vec& h, const Vec& lo, const Vec& up, const Vec& w0, const Vec& y0,
      int iters, double alpha, bool record) {
    if (!factored) throw std::runtime_error("solve: call factor first");
    if (x0.size() != nx || c.size() != N * nx || h.size() != n_w || lo.size() != n_rows || up.size() != n_rows ||
        w0.size() != n_w || y0.size() != n_rows)
      throw std::invalid_argument("solve: wrong vector sizes");
    for (int k = 0; k < N; ++k) Pc[k].noalias() = P[k + 1] * c.segment(k * nx, nx);
    // warm start: roll the inputs of w0 out from x0 (dynamically feasible), z = S w, y = y0
    w.segment(0, nx) = x0;
    for (int k = 0; k < N; ++k) {
      auto x = w.segment(woff[k], nx);
      auto xn = w.segment(woff[k + 1], nx);
      xn = c.segment(k * nx, nx);
      xn.noalias() += A[k] * x;
      if (nu[k] > 0) {
        w.segment(woff[k] + nx, nu[k]) = w0.segment(woff[k] + nx, nu[k]);
        xn.noalias() += B[k] * w.segment(woff[k] + nx, nu[k]);
      }
    }
    y = y0;
    stage_values(w, z);
    MatrixXd hist(record ? iters : 0, 3);
    const VectorXd rinv = rho.cwiseInverse();
    for (int it = 0; it < iters; ++it) {
      t = y - rho.cwiseProduct(z);
      g = h - sigma * w;
      for (int k = 0; k <= N; ++k)
        if (m[k] > 0) g.segment(woff[k], ns(k)).noalias() += S[k].transpose() * t.segment(roff[k], m[k]);
      solve_x(x0, c, wt);
      stage_values(wt, zt);
      w = alpha * wt + (1.0 - alpha) * w;
      zr = alpha * zt + (1.0 - alpha) * z;
      // z+ = clip(zr + y / rho), y+ = y + rho (zr - z+)
      z = (zr + y.cwiseProduct(rinv)).cwiseMax(lo).cwiseMin(up);
      y.noalias() += rho.cwiseProduct(zr - z);
      if (record) {
        hist(it, 0) = primal_res(w, z);
        hist(it, 1) = dual_res(h, w, y);
        hist(it, 2) = dynamics_res(x0, c, w);
      }
    }
    const double pr = primal_res(w, z), dr = dual_res(h, w, y), dy = dynamics_res(x0, c, w);
    return {w, y, z, hist, pr, dr, dy};
  }
};

}  // namespace

NB_MODULE(wbmpc_native, mod) {
  mod.doc() = "ADMM (OSQP splitting) with a Riccati x-update for stagewise QPs (Eigen " +
              std::to_string(EIGEN_WORLD_VERSION) + "." + std::to_string(EIGEN_MAJOR_VERSION) + "." +
              std::to_string(EIGEN_MINOR_VERSION) + ")";
  mod.attr("eigen_version") = std::to_string(EIGEN_WORLD_VERSION) + "." + std::to_string(EIGEN_MAJOR_VERSION) +
                              "." + std::to_string(EIGEN_MINOR_VERSION);
  nb::class_<RiccatiAdmm>(mod, "RiccatiAdmm")
      .def(nb::init<int, int, std::vector<int>, std::vector<int>>(), nb::arg("N"), nb::arg("nx"), nb::arg("nu"),
           nb::arg("m"))
      .def("factor", &RiccatiAdmm::factor, nb::arg("A"), nb::arg("B"), nb::arg("S"), nb::arg("H"), nb::arg("rho"),
           nb::arg("sigma"), "Riccati factorisation (depends on A, B, S, H, rho, sigma only).")
      .def("solve", &RiccatiAdmm::solve, nb::arg("x0"), nb::arg("c"), nb::arg("h"), nb::arg("lo"), nb::arg("up"),
           nb::arg("w0"), nb::arg("y0"), nb::arg("iters"), nb::arg("alpha"), nb::arg("record") = false,
           nb::call_guard<nb::gil_scoped_release>(),
           "Fixed number of ADMM iterations -> (w, y, z, history, primal_res, dual_res, dynamics_res).")
      .def_ro("n_w", &RiccatiAdmm::n_w)
      .def_ro("n_rows", &RiccatiAdmm::n_rows);
}
