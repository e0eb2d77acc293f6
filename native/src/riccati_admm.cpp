// ADMM (OSQP's splitting) for stagewise optimal-control QPs with the x-update solved by a Riccati
// recursion. Same algorithm, layout and conventions as services/planner/qp/admm_riccati.py (the
// NumPy reference); see that module's docstring for the equations.
//
// Layout: w = [x_0, u_0, x_1, u_1, ..., x_N]; stage rows s_k = S_k w_k (S_k = [C_k D_k], S_N = C_N),
// concatenated over k = 0..N. factor() depends on H, A, B, S, rho (per row) and sigma only; solve()
// runs a fixed number of iterations, each a backward pass on vectors and a forward pass.
//
// Sparsity: the patterns of A_k, B_k, S_k and H_k are given once to the constructor (local (row, col)
// per stage, stages concatenated, offsets per stage); factor() takes the values in pattern order and
// writes them into the stored sparse matrices through a permutation computed at construction.
// A_k, B_k, H_k are stored column-major, S_k row-major (and by kind of row, below). P_k, the
// Cholesky factor L_k of Quu_k, its inverse Li_k = L_k^-1 and Y_k = L_k^-1 Qux_k are dense; Y_k
// replaces the gain (K_k = -L_k^-T Y_k, P_k = Qxx_k - Y_k^T Y_k). With Li_k an iteration is products
// only (no triangular solve: those are latency-bound chains at these sizes). factor() uses the
// symmetric part of H_k and computes the symmetric matrices in their lower triangles; the outer
// products rho_r s_r s_r^T of the rows of S_k with many nonzeros are one dense rank update (SYRK) of
// the stage matrix, the short rows (bounds, swing forces, friction) go in entry by entry. In the
// iterations, S w and S^T t take the rows by kind: the long rows as a dense block per stage, the
// one-nonzero rows as triples, the others as padded segments (runs of columns merged across small
// gaps, the gaps stored as zeros): contiguous dot products and axpys instead of one index per nonzero.
// With ``single`` the iterations' products with Li_k and Y_k are in float (solve_x_t).
#include <nanobind/nanobind.h>
#include <nanobind/ndarray.h>
#include <nanobind/eigen/dense.h>
#include <nanobind/stl/vector.h>
#include <nanobind/stl/string.h>
#include <nanobind/stl/tuple.h>

#include <Eigen/Dense>
#include <Eigen/SparseCore>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <mutex>
#include <numeric>
#include <stdexcept>
#include <string>
#include <vector>

namespace nb = nanobind;
using Eigen::MatrixXd;
using Eigen::VectorXd;

namespace {

using Vec = Eigen::Ref<const VectorXd>;
using SpCol = Eigen::SparseMatrix<double, Eigen::ColMajor, int>;
using SpRow = Eigen::SparseMatrix<double, Eigen::RowMajor, int>;
using IndexArray = nb::ndarray<nb::ro, nb::ndim<1>, nb::device::cpu>;

std::vector<int64_t> read_index(const IndexArray& a, const std::string& name) {
  const size_t n = a.shape(0);
  std::vector<int64_t> out(n);
  if (n == 0) return out;
  const int64_t st = a.stride(0);
  if (a.dtype() == nb::dtype<int64_t>()) {
    const auto* p = static_cast<const int64_t*>(a.data());
    for (size_t i = 0; i < n; ++i) out[i] = p[(int64_t)i * st];
  } else if (a.dtype() == nb::dtype<int32_t>()) {
    const auto* p = static_cast<const int32_t*>(a.data());
    for (size_t i = 0; i < n; ++i) out[i] = p[(int64_t)i * st];
  } else {
    throw std::invalid_argument(name + ": index arrays must have dtype int32 or int64");
  }
  return out;
}

// One stage block of a pattern: the sparse matrix (values written by factor) and, for every pattern
// entry of the stage (in the caller's order), its position in the matrix's value array.
template <typename Sp>
struct Block {
  Sp mat;
  std::vector<int> perm;
  int64_t voff = 0;      // offset of the stage's first value in the flat value array
};

// Builds the blocks of one pattern (stages concatenated, ptr = per-stage offsets), validating sizes,
// ranges and duplicates. dims[k] = (rows, cols) of stage k's block.
template <typename Sp>
std::vector<Block<Sp>> build_blocks(const std::string& name, const IndexArray& rows_a, const IndexArray& cols_a,
                                    const IndexArray& ptr_a, const std::vector<std::pair<int, int>>& dims,
                                    int64_t& nnz_total) {
  const std::vector<int64_t> rows = read_index(rows_a, name + "_rows"), cols = read_index(cols_a, name + "_cols"),
                             ptr = read_index(ptr_a, name + "_ptr");
  const size_t nst = dims.size();
  if (rows.size() != cols.size())
    throw std::invalid_argument(name + "_rows and " + name + "_cols must have the same length (" +
                                std::to_string(rows.size()) + " != " + std::to_string(cols.size()) + ")");
  if (ptr.size() != nst + 1)
    throw std::invalid_argument(name + "_ptr must have " + std::to_string(nst + 1) + " entries, got " +
                                std::to_string(ptr.size()));
  if (ptr[0] != 0) throw std::invalid_argument(name + "_ptr[0] must be 0");
  for (size_t k = 0; k < nst; ++k)
    if (ptr[k + 1] < ptr[k])
      throw std::invalid_argument(name + "_ptr must be non-decreasing (stage " + std::to_string(k) + ")");
  if (ptr[nst] != (int64_t)rows.size())
    throw std::invalid_argument(name + "_ptr[-1] (" + std::to_string(ptr[nst]) + ") must equal len(" + name +
                                "_rows) (" + std::to_string(rows.size()) + ")");
  constexpr bool row_major = Sp::IsRowMajor;
  std::vector<Block<Sp>> out(nst);
  for (size_t k = 0; k < nst; ++k) {
    const int nr = dims[k].first, nc = dims[k].second;
    const int64_t b = ptr[k], nz = ptr[k + 1] - ptr[k];
    if (nz > (int64_t)nr * (int64_t)nc)
      throw std::invalid_argument(name + " stage " + std::to_string(k) + ": " + std::to_string(nz) +
                                  " entries in a " + std::to_string(nr) + " x " + std::to_string(nc) +
                                  " block (duplicates)");
    const int n_outer = row_major ? nr : nc, n_inner = row_major ? nc : nr;
    std::vector<int> outer_ptr(n_outer + 1, 0), inner(nz), pos(nz), order(nz);
    for (int64_t i = 0; i < nz; ++i) {
      const int64_t r = rows[b + i], c = cols[b + i];
      if (r < 0 || r >= nr || c < 0 || c >= nc)
        throw std::invalid_argument(name + " stage " + std::to_string(k) + ": entry (" + std::to_string(r) + ", " +
                                    std::to_string(c) + ") out of range for a " + std::to_string(nr) + " x " +
                                    std::to_string(nc) + " block");
      ++outer_ptr[(row_major ? r : c) + 1];
    }
    for (int o = 0; o < n_outer; ++o) outer_ptr[o + 1] += outer_ptr[o];
    // entries grouped by outer index, sorted by inner index within each outer
    std::iota(order.begin(), order.end(), 0);
    auto key = [&](int i) {
      const int64_t r = rows[b + i], c = cols[b + i];
      return row_major ? r * n_inner + c : c * n_inner + r;
    };
    std::sort(order.begin(), order.end(), [&](int i, int j) { return key(i) < key(j); });
    for (int64_t q = 0; q < nz; ++q) {
      const int i = order[q];
      if (q > 0 && key(order[q - 1]) == key(i))
        throw std::invalid_argument(name + " stage " + std::to_string(k) + ": duplicate entry (" +
                                    std::to_string(rows[b + i]) + ", " + std::to_string(cols[b + i]) + ")");
      inner[q] = (int)(row_major ? cols[b + i] : rows[b + i]);
      pos[i] = (int)q;
    }
    std::vector<double> zeros(nz, 0.0);
    Eigen::Map<const Sp> view(nr, nc, (Eigen::Index)nz, outer_ptr.data(), inner.data(), zeros.data());
    out[k].mat = view;
    out[k].mat.makeCompressed();
    out[k].perm = std::move(pos);
    out[k].voff = b;
  }
  nnz_total = ptr[nst];
  return out;
}

template <typename Sp>
void write_values(std::vector<Block<Sp>>& blocks, const Vec& vals) {
  const double* v = vals.data();
  for (auto& bl : blocks) {
    double* dst = bl.mat.valuePtr();
    const double* src = v + bl.voff;
    const int nz = (int)bl.perm.size();
    for (int i = 0; i < nz; ++i) dst[bl.perm[i]] = src[i];
  }
}

// ---------------------------------------------------------------- sparse kernels (raw CSC / CSR arrays)

// sum_q v[q] x[idx[q]] with independent accumulators (the loop is otherwise bound by the add latency)
inline double sparse_dot(const int* idx, const double* v, int n, const double* x) {
  double a0 = 0.0, a1 = 0.0, a2 = 0.0, a3 = 0.0;
  int q = 0;
  for (; q + 4 <= n; q += 4) {
    a0 += v[q] * x[idx[q]];
    a1 += v[q + 1] * x[idx[q + 1]];
    a2 += v[q + 2] * x[idx[q + 2]];
    a3 += v[q + 3] * x[idx[q + 3]];
  }
  for (; q < n; ++q) a0 += v[q] * x[idx[q]];
  return (a0 + a1) + (a2 + a3);
}

// sum_t v[t] x[t] for the short segments of S's rows (8-21 entries): four scalar accumulators (a SIMD
// reduction pays its horizontal sum per segment, which cost more than the products here)
inline double contiguous_dot(const double* v, const double* x, int n) {
  double a0 = 0.0, a1 = 0.0, a2 = 0.0, a3 = 0.0;
  int t = 0;
  for (; t + 4 <= n; t += 4) {
    a0 += v[t] * x[t];
    a1 += v[t + 1] * x[t + 1];
    a2 += v[t + 2] * x[t + 2];
    a3 += v[t + 3] * x[t + 3];
  }
  for (; t < n; ++t) a0 += v[t] * x[t];
  return (a0 + a1) + (a2 + a3);
}

// y += M x, M column-major
inline void csc_mv_add(const SpCol& M, const double* x, double* y) {
  const int* op = M.outerIndexPtr();
  const int* ip = M.innerIndexPtr();
  const double* vp = M.valuePtr();
  for (Eigen::Index j = 0; j < M.cols(); ++j) {
    const double xj = x[j];
    for (int q = op[j]; q < op[j + 1]; ++q) y[ip[q]] += vp[q] * xj;
  }
}

// y += M^T x, M column-major
inline void csc_mtv_add(const SpCol& M, const double* x, double* y) {
  const int* op = M.outerIndexPtr();
  const int* ip = M.innerIndexPtr();
  const double* vp = M.valuePtr();
  for (Eigen::Index j = 0; j < M.cols(); ++j) y[j] += sparse_dot(ip + op[j], vp + op[j], op[j + 1] - op[j], x);
}

// y += M x and y += M^T x over the nonzeros in one flat loop (col[q]: the column of nonzero q): for
// the dynamics blocks A_k, B_k, whose columns hold one or two nonzeros each, the loop over the
// columns costs more than the products (the iterations 3-4 % faster than with csc_mv_add /
// csc_mtv_add, paired on recorded planner QPs, N 32)
inline void flat_mv_add(const SpCol& M, const int* col, const double* x, double* y) {
  const int* ip = M.innerIndexPtr();
  const double* vp = M.valuePtr();
  const int nz = (int)M.nonZeros();
  for (int q = 0; q < nz; ++q) y[ip[q]] += vp[q] * x[col[q]];
}

inline void flat_mtv_add(const SpCol& M, const int* col, const double* x, double* y) {
  const int* ip = M.innerIndexPtr();
  const double* vp = M.valuePtr();
  const int nz = (int)M.nonZeros();
  for (int q = 0; q < nz; ++q) y[col[q]] += vp[q] * x[ip[q]];
}

// the column of every nonzero of a column-major matrix, in value order
std::vector<int> nonzero_columns(const SpCol& M) {
  std::vector<int> out(M.nonZeros());
  const int* op = M.outerIndexPtr();
  for (Eigen::Index j = 0; j < M.outerSize(); ++j)
    for (int q = op[j]; q < op[j + 1]; ++q) out[q] = (int)j;
  return out;
}

// dst += D Sp (dense times column-major sparse) by column axpys, four at a time. lower: only rows >= j of
// column j (the lower triangle of a square result).
template <typename Dst, typename Dense>
void dense_times_csc_add(Dst& dst, const Dense& D, const SpCol& sp, bool lower) {
  const int* op = sp.outerIndexPtr();
  const int* ip = sp.innerIndexPtr();
  const double* vp = sp.valuePtr();
  const Eigen::Index nr = dst.rows();
  for (Eigen::Index j = 0; j < sp.cols(); ++j) {
    const Eigen::Index r0 = lower ? j : 0, n = nr - r0;
    if (n <= 0) continue;
    auto d = dst.col(j).segment(r0, n);
    int q = op[j];
    const int e = op[j + 1];
    for (; q + 4 <= e; q += 4)
      d += vp[q] * D.col(ip[q]).segment(r0, n) + vp[q + 1] * D.col(ip[q + 1]).segment(r0, n) +
           vp[q + 2] * D.col(ip[q + 2]).segment(r0, n) + vp[q + 3] * D.col(ip[q + 3]).segment(r0, n);
    for (; q + 2 <= e; q += 2)
      d += vp[q] * D.col(ip[q]).segment(r0, n) + vp[q + 1] * D.col(ip[q + 1]).segment(r0, n);
    if (q < e) d += vp[q] * D.col(ip[q]).segment(r0, n);
  }
}

// d[0..n) += a s[0..n)
inline void axpy(double* d, const double* src, int n, double a) {
  if (n == 1) {
    *d += a * *src;
    return;
  }
  for (int t = 0; t < n; ++t) d[t] += a * src[t];
}

// X = L^-1 for a lower triangular L (lower triangle of X; its upper triangle is set to zero):
// recursive 2 x 2 blocks, X21 = -X22 L21 X11, so that the work is in triangular products
// (L^-1 by a triangular solve on the identity would do twice the work, in a latency-bound kernel);
// blocks of up to 16 rows by the plain loops (the factorisation 0.96x as fast as with 8, paired on
// recorded planner QPs at N 32 and N 16; 32 as 8)
using MatRef = Eigen::Ref<MatrixXd, 0, Eigen::OuterStride<>>;
using CMatRef = Eigen::Ref<const MatrixXd, 0, Eigen::OuterStride<>>;

void lower_inverse(const CMatRef& L, MatRef X) {
  const Eigen::Index n = L.rows();
  if (n <= 16) {
    X.setZero();
    for (Eigen::Index j = 0; j < n; ++j) {
      X(j, j) = 1.0 / L(j, j);
      for (Eigen::Index i = j + 1; i < n; ++i) {
        double a = 0.0;
        for (Eigen::Index l = j; l < i; ++l) a += L(i, l) * X(l, j);
        X(i, j) = -a / L(i, i);
      }
    }
    return;
  }
  const Eigen::Index h = ((n / 2 + 3) / 4) * 4;
  lower_inverse(L.topLeftCorner(h, h), X.topLeftCorner(h, h));
  lower_inverse(L.bottomRightCorner(n - h, n - h), X.bottomRightCorner(n - h, n - h));
  X.topRightCorner(h, n - h).setZero();
  auto X21 = X.bottomLeftCorner(n - h, h);
  X21.noalias() = L.bottomLeftCorner(n - h, h) * X.topLeftCorner(h, h).triangularView<Eigen::Lower>();
  X21 = -(X.bottomRightCorner(n - h, n - h).triangularView<Eigen::Lower>() * X21).eval();
}

// upper triangle := lower triangle
inline void mirror_lower(MatrixXd& M) {
  const Eigen::Index n = M.rows();
  for (Eigen::Index j = 1; j < n; ++j)
    for (Eigen::Index i = 0; i < j; ++i) M(i, j) = M(j, i);
}

// position of the entry (j, i) for every entry (i, j) of a column-major matrix; -1 if absent
std::vector<int> mirror_positions(const SpCol& H) {
  std::vector<int> out(H.nonZeros(), -1);
  const int* op = H.outerIndexPtr();
  const int* ip = H.innerIndexPtr();
  for (Eigen::Index j = 0; j < H.outerSize(); ++j)
    for (int q = op[j]; q < op[j + 1]; ++q) {
      const int i = ip[q];
      const int* b = ip + op[i];
      const int* e = ip + op[i + 1];
      const int* f = std::lower_bound(b, e, (int)j);
      if (f != e && *f == (int)j) out[q] = (int)(f - ip);
    }
  return out;
}

class RiccatiAdmm {
 public:
  int N = 0, nx = 0;
  std::vector<int> nu, m, woff, roff;   // per stage sizes and offsets into w and the rows
  int n_w = 0, n_rows = 0, nu_max = 0;
  int64_t nnz_A = 0, nnz_B = 0, nnz_S = 0, nnz_H = 0;
  double sigma = 1e-6;
  bool factored = false;

  std::vector<Block<SpCol>> A, B, H;
  std::vector<Block<SpRow>> S;   // row-major: S w and the outer products in factor
  std::vector<std::vector<int>> H_mirror;   // per stage: position of H(j, i) for the entry H(i, j)
  std::vector<std::vector<int>> A_col, B_col;   // per stage: the column of each nonzero (flat products)
  // the rows of S_k as padded segments for the products S w and S^T y of the iterations: the runs of
  // a row merged across gaps of at most kPadGap zeros (stored as zeros), so that most rows are one or
  // a few contiguous dot products / axpys. Values in ``val`` (written by factor through ``pos``).
  static constexpr int kPadGap = 8;
  // Three kinds of rows: those with at least kDenseRow nonzeros (the base-dynamics rows, 6 of a stage's
  // 84 rows but 63 % of its nonzeros) are the rows of a dense row-major block blk (nd x ns, zeros
  // stored), so that S w and S^T y on them are two small dense products; the rows with one nonzero (the
  // bounds, 48 of 84) are (row, column, value) triples, a gather and a scatter; the others are padded
  // segments (``rows``: which rows, their segments [row_ptr[i], row_ptr[i + 1])).
  using RowMat = Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
  struct Segs {
    std::vector<int> rows, row_ptr, off, col, len;
    std::vector<double> val;
    std::vector<int> one_row, one_col;
    std::vector<double> one_val;
    RowMat blk;
    std::vector<char> kind;        // per nonzero q of S_k: 0 segment, 1 single, 2 block
    std::vector<int> pos;          // per nonzero q: index in val, one_val or blk's data
  };
  std::vector<Segs> S_segs;
  mutable VectorXd dwork;                              // the block rows' values (stage_values*)
  // rows with at least this many nonzeros go into the stage matrix by the dense rank update (the NMPC's
  // base-dynamics rows, 81-84 nonzeros); shorter ones entry by entry. Paired on recorded planner QPs:
  // 24 factors 0.95x as fast as 4 (N 32 and N 16); 12 and 40 about as 24; 100 (no rank update) 1.3x
  static constexpr int kDenseRow = 24;
  std::vector<std::vector<int>> dense_rows, sparse_rows;   // per stage: rows of S_k by their nonzero count
  MatrixXd Qw, Uw;                                          // stage_hessian work
  // Riccati: P_k (nx x nx), L_k (lower Cholesky factor of Quu_k, in the lower triangle),
  // Y_k = L_k^-1 Qux_k (so K_k = -L_k^-T Y_k and P_k = Qxx_k - Y_k^T Y_k)
  std::vector<MatrixXd> P, L, Y, Li;   // Li = L^-1 (lower triangular): the iterations are products only
  bool single = false;                     // the products with Li_k, Y_k in float (solve_x_t)
  std::vector<Eigen::MatrixXf> Yf, Lif;    // float copies of Y_k, Li_k (single only)
  std::vector<Eigen::VectorXf> vf;         // v_k (single)
  Eigen::VectorXf qf1, qf2, xf;            // solve_x_t work (single)
  VectorXd qd1, qd2, xd;                   // solve_x_t work (double)
  VectorXd rho, rinv;

  MatrixXd PA, PB, TA, TB;   // factor work
  std::vector<VectorXd> v, Pc;   // per stage: L^-1 q_u of the backward pass, P_k+1 c_k
  VectorXd g, t, wt, zt, zr, w, y, z, s, p, lam, tmp, ru;
  std::mutex mtx;   // the GIL is released: serialise factor / solve on one object

  RiccatiAdmm(int N_, int nx_, std::vector<int> nu_, std::vector<int> m_, const IndexArray& A_rows,
              const IndexArray& A_cols, const IndexArray& A_ptr, const IndexArray& B_rows, const IndexArray& B_cols,
              const IndexArray& B_ptr, const IndexArray& S_rows, const IndexArray& S_cols, const IndexArray& S_ptr,
              const IndexArray& H_rows, const IndexArray& H_cols, const IndexArray& H_ptr, bool single_ = false)
      : N(N_), nx(nx_), nu(std::move(nu_)), m(std::move(m_)), single(single_) {
    if (N < 1 || nx < 1) throw std::invalid_argument("N >= 1 and nx >= 1 required");
    if ((int)nu.size() != N)
      throw std::invalid_argument("len(nu) must be N (" + std::to_string(N) + "), got " + std::to_string(nu.size()));
    if ((int)m.size() != N + 1)
      throw std::invalid_argument("len(m) must be N + 1 (" + std::to_string(N + 1) + "), got " +
                                  std::to_string(m.size()));
    for (int k = 0; k < N; ++k)
      if (nu[k] < 0) throw std::invalid_argument("nu[" + std::to_string(k) + "] < 0");
    for (int k = 0; k <= N; ++k)
      if (m[k] < 0) throw std::invalid_argument("m[" + std::to_string(k) + "] < 0");
    woff.resize(N + 2);
    roff.resize(N + 2);
    woff[0] = 0;
    roff[0] = 0;
    for (int k = 0; k <= N; ++k) {
      woff[k + 1] = woff[k] + ns(k);
      roff[k + 1] = roff[k] + m[k];
      if (k < N) nu_max = std::max(nu_max, nu[k]);
    }
    n_w = woff[N + 1];
    n_rows = roff[N + 1];

    std::vector<std::pair<int, int>> dA(N, {nx, nx}), dB(N), dS(N + 1), dH(N + 1);
    for (int k = 0; k < N; ++k) dB[k] = {nx, nu[k]};
    for (int k = 0; k <= N; ++k) {
      dS[k] = {m[k], ns(k)};
      dH[k] = {ns(k), ns(k)};
    }
    A = build_blocks<SpCol>("A", A_rows, A_cols, A_ptr, dA, nnz_A);
    B = build_blocks<SpCol>("B", B_rows, B_cols, B_ptr, dB, nnz_B);
    S = build_blocks<SpRow>("S", S_rows, S_cols, S_ptr, dS, nnz_S);
    H = build_blocks<SpCol>("H", H_rows, H_cols, H_ptr, dH, nnz_H);
    for (int k = 0; k < N; ++k) {
      A_col.push_back(nonzero_columns(A[k].mat));
      B_col.push_back(nonzero_columns(B[k].mat));
    }
    H_mirror.resize(N + 1);
    S_segs.resize(N + 1);
    for (int k = 0; k <= N; ++k) {
      H_mirror[k] = mirror_positions(H[k].mat);
      for (size_t q = 0; q < H_mirror[k].size(); ++q)
        if (H_mirror[k][q] < 0)
          throw std::invalid_argument("H stage " + std::to_string(k) +
                                      ": pattern not symmetric (list both triangles of H_k)");
      const SpRow& Sk = S[k].mat;
      const int* ip = Sk.innerIndexPtr();
      dense_rows.resize(N + 1);
      sparse_rows.resize(N + 1);
      for (int r = 0; r < m[k]; ++r)
        (Sk.outerIndexPtr()[r + 1] - Sk.outerIndexPtr()[r] >= kDenseRow ? dense_rows[k] : sparse_rows[k]).push_back(r);
      Segs& G = S_segs[k];
      const int* sop = Sk.outerIndexPtr();
      std::vector<char> row_kind(m[k], 0);
      for (int r : dense_rows[k]) row_kind[r] = 2;
      for (int r = 0; r < m[k]; ++r)
        if (row_kind[r] == 0 && sop[r + 1] - sop[r] == 1) row_kind[r] = 1;
      G.kind.assign(Sk.nonZeros(), 0);
      G.pos.assign(Sk.nonZeros(), -1);
      G.blk.setZero((Eigen::Index)dense_rows[k].size(), ns(k));
      for (size_t i = 0; i < dense_rows[k].size(); ++i) {
        const int r = dense_rows[k][i];
        for (int q = sop[r]; q < sop[r + 1]; ++q) {
          G.kind[q] = 2;
          G.pos[q] = (int)i * ns(k) + ip[q];
        }
      }
      G.row_ptr.push_back(0);
      for (int r = 0; r < m[k]; ++r) {
        if (row_kind[r] == 1) {
          G.kind[sop[r]] = 1;
          G.pos[sop[r]] = (int)G.one_row.size();
          G.one_row.push_back(r);
          G.one_col.push_back(ip[sop[r]]);
        }
        if (row_kind[r] != 0) continue;
        G.rows.push_back(r);
        for (int q = sop[r]; q < sop[r + 1]; ++q) {
          const int c = ip[q];
          const bool extend = q > sop[r] && c - ip[q - 1] - 1 <= kPadGap;
          if (extend) {
            G.len.back() = c - G.col.back() + 1;
          } else {
            G.off.push_back(-1);
            G.col.push_back(c);
            G.len.push_back(1);
          }
        }
        G.row_ptr.push_back((int)G.len.size());
      }
      G.one_val.assign(G.one_row.size(), 0.0);
      int total = 0;
      for (size_t i = 0; i < G.len.size(); ++i) {
        G.off[i] = total;
        total += G.len[i];
      }
      G.val.assign(total, 0.0);
      for (size_t i = 0; i < G.rows.size(); ++i) {
        const int r = G.rows[i];
        int j = G.row_ptr[i];
        for (int q = sop[r]; q < sop[r + 1]; ++q) {
          while (ip[q] >= G.col[j] + G.len[j]) ++j;
          G.pos[q] = G.off[j] + ip[q] - G.col[j];
        }
      }
    }

    P.resize(N + 1);
    L.resize(N);
    Li.resize(N);
    Y.resize(N);
    v.resize(N);
    Pc.resize(N);
    for (int k = 0; k <= N; ++k) P[k].setZero(nx, nx);
    for (int k = 0; k < N; ++k) {
      L[k].setZero(nu[k], nu[k]);
      Li[k].setZero(nu[k], nu[k]);
      Y[k].setZero(nu[k], nx);
      v[k].setZero(nu[k]);
      Pc[k].setZero(nx);
    }
    if (single) {
      Yf.resize(N);
      Lif.resize(N);
      vf.resize(N);
      for (int k = 0; k < N; ++k) {
        Yf[k].setZero(nu[k], nx);
        Lif[k].setZero(nu[k], nu[k]);
        vf[k].setZero(nu[k]);
      }
    }
    qf1.setZero(nu_max); qf2.setZero(nu_max); xf.setZero(nx);
    qd1.setZero(nu_max); qd2.setZero(nu_max); xd.setZero(nx);
    PA.setZero(nx, nx);
    TA.setZero(nx, nx);
    PB.setZero(nx, nu_max);
    TB.setZero(nu_max, nx);
    int nd_max = 0;
    for (int k = 0; k <= N; ++k) nd_max = std::max(nd_max, (int)dense_rows[k].size());
    dwork.setZero(std::max(nd_max, 1));
    Qw.setZero(nx + nu_max, nx + nu_max);
    Uw.setZero(nx + nu_max, std::max(nd_max, 1));
    g.setZero(n_w); wt.setZero(n_w); w.setZero(n_w); tmp.setZero(n_w);
    t.setZero(n_rows); zt.setZero(n_rows); zr.setZero(n_rows); y.setZero(n_rows); z.setZero(n_rows);
    rho.setZero(n_rows); rinv.setZero(n_rows);
    s.setZero(nx); p.setZero(nx); lam.setZero(nx); ru.setZero(nu_max);
  }

  int ns(int k) const { return nx + (k < N ? nu[k] : 0); }

  // Lower triangle of Q_k = sym(H_k) + sigma I + sum_r rho_r s_r s_r^T, split into its blocks:
  // Qxx (lower) into Qxx, Qux into Qux, Quu (lower) into Quu (the latter two only for k < N).
  // The rows of S_k with at least kDenseRow nonzeros go in as one dense rank update U U^T (U = S_d^T
  // R_d^1/2, a SYRK on the whole stage matrix); the short rows (bounds, swing, friction) entry by entry.
  void stage_hessian(int k, MatrixXd& Qxx, MatrixXd* Qux, MatrixXd* Quu) {
    const int n = ns(k), nuk = k < N ? nu[k] : 0;
    auto Q = Qw.topLeftCorner(n, n);
    const SpRow& Sk = S[k].mat;
    const int* ip = Sk.innerIndexPtr();
    const double* vp = Sk.valuePtr();
    const int* op = Sk.outerIndexPtr();
    const std::vector<int>& dr = dense_rows[k];
    const int nd = (int)dr.size();
    Q.setZero();
    if (nd > 0) {                                // U = blk^T R_d^1/2: the block rows of the iterations
      auto U = Uw.topLeftCorner(n, nd);
      const RowMat& blk = S_segs[k].blk;
      for (int i = 0; i < nd; ++i) U.col(i) = std::sqrt(rho[roff[k] + dr[i]]) * blk.row(i).transpose();
      Q.selfadjointView<Eigen::Lower>().rankUpdate(U);
    }
    for (int r : sparse_rows[k]) {
      const double rr = rho[roff[k] + r];
      for (int a = op[r]; a < op[r + 1]; ++a) {
        const double va = rr * vp[a];
        for (int b2 = a; b2 < op[r + 1]; ++b2) Q(ip[b2], ip[a]) += va * vp[b2];   // ip[b2] >= ip[a]: lower
      }
    }
    const SpCol& Hk = H[k].mat;
    const int* hop = Hk.outerIndexPtr();
    const int* hip = Hk.innerIndexPtr();
    const double* hv = Hk.valuePtr();
    const int* hm = H_mirror[k].data();
    for (int j = 0; j < n; ++j)
      for (int q = hop[j]; q < hop[j + 1]; ++q) {
        const int i = hip[q];
        if (i < j) continue;
        Q(i, j) += (i == j) ? hv[q] : 0.5 * (hv[q] + hv[hm[q]]);
      }
    Q.diagonal().array() += sigma;
    Qxx.triangularView<Eigen::Lower>() = Q.topLeftCorner(nx, nx);
    if (nuk > 0) {
      *Qux = Q.bottomLeftCorner(nuk, nx);
      Quu->triangularView<Eigen::Lower>() = Q.bottomRightCorner(nuk, nuk);
    }
  }

  void factor(const Vec& A_vals, const Vec& B_vals, const Vec& S_vals, const Vec& H_vals, const Vec& rho_,
              double sigma_) {
    std::lock_guard<std::mutex> lock(mtx);
    if (A_vals.size() != nnz_A || B_vals.size() != nnz_B || S_vals.size() != nnz_S || H_vals.size() != nnz_H)
      throw std::invalid_argument("factor: value arrays must have the pattern lengths (A " + std::to_string(nnz_A) +
                                  ", B " + std::to_string(nnz_B) + ", S " + std::to_string(nnz_S) + ", H " +
                                  std::to_string(nnz_H) + "), got (" + std::to_string(A_vals.size()) + ", " +
                                  std::to_string(B_vals.size()) + ", " + std::to_string(S_vals.size()) + ", " +
                                  std::to_string(H_vals.size()) + ")");
    if (rho_.size() != n_rows)
      throw std::invalid_argument("factor: rho must have n_rows (" + std::to_string(n_rows) + ") entries, got " +
                                  std::to_string(rho_.size()));
    for (Eigen::Index i = 0; i < rho_.size(); ++i)
      if (!(rho_[i] > 0.0) || !std::isfinite(rho_[i]))
        throw std::invalid_argument("factor: rho must be positive and finite (row " + std::to_string(i) + ")");
    if (!(sigma_ >= 0.0) || !std::isfinite(sigma_)) throw std::invalid_argument("factor: sigma must be >= 0, finite");
    factored = false;
    write_values(A, A_vals);
    write_values(B, B_vals);
    write_values(S, S_vals);
    for (int k = 0; k <= N; ++k) {
      Segs& G = S_segs[k];
      const double* vp = S[k].mat.valuePtr();
      double* dst[3] = {G.val.data(), G.one_val.data(), G.blk.data()};
      for (size_t q = 0; q < G.pos.size(); ++q) dst[(int)G.kind[q]][G.pos[q]] = vp[q];
    }
    write_values(H, H_vals);
    rho = rho_;
    rinv = rho.cwiseInverse();
    sigma = sigma_;

    stage_hessian(N, P[N], nullptr, nullptr);
    mirror_lower(P[N]);
    for (int k = N - 1; k >= 0; --k) {
      const int nuk = nu[k];
      MatrixXd& Pk = P[k];
      MatrixXd& Lk = L[k];
      MatrixXd& Yk = Y[k];
      stage_hessian(k, Pk, &Yk, &Lk);           // Pk <- Q_xx, Yk <- Q_ux, Lk <- Q_uu (lower triangles)
      const MatrixXd& Pn = P[k + 1];            // symmetric
      const SpCol& Ak = A[k].mat;
      const SpCol& Bk = B[k].mat;
      // TA = A^T P' = (P' A)^T;  Qxx = Q_xx + TA A (lower)
      PA.setZero();
      dense_times_csc_add(PA, Pn, Ak, false);
      TA = PA.transpose();
      dense_times_csc_add(Pk, TA, Ak, true);
      if (nuk > 0) {
        // TB = B^T P';  Quu = Q_uu + TB B (lower), Qux = Q_ux + TB A
        auto PBk = PB.leftCols(nuk);
        auto TBk = TB.topRows(nuk);
        PBk.setZero();
        dense_times_csc_add(PBk, Pn, Bk, false);
        TBk = PBk.transpose();
        dense_times_csc_add(Lk, TBk, Bk, true);
        dense_times_csc_add(Yk, TBk, Ak, false);
        // L L^T = Quu, Y = L^-1 Qux, P = Qxx - Y^T Y (= Qxx + Qux^T K with K = -Quu^-1 Qux)
        Eigen::LLT<Eigen::Ref<MatrixXd>, Eigen::Lower> llt(Lk);
        if (llt.info() != Eigen::Success)
          throw std::runtime_error("factor: Quu not positive definite at stage " + std::to_string(k));
        MatrixXd& Lik = Li[k];
        lower_inverse(Lk, Lik);
        TBk = Yk;                                     // Y = Li Qux (TB is free here)
        Yk.noalias() = Lik.triangularView<Eigen::Lower>() * TBk;
        Pk.selfadjointView<Eigen::Lower>().rankUpdate(Yk.transpose(), -1.0);
      }
      mirror_lower(Pk);
      if (single && nuk > 0) {
        Yf[k] = Y[k].cast<float>();
        Lif[k] = Li[k].cast<float>();
      }
    }
    factored = true;
  }

  // w = argmin 1/2 w^T Q w + g^T w s.t. dynamics (g in this->g), result into out. With v_k = L_k^-1 q_u:
  // p_k = q_x + K^T q_u = q_x - Y^T v_k and u_k = K x_k + k_k = -L^-T (v_k + Y x_k).
  // The products with Li_k and Y_k are in the scalar type of their storage: double, or float (``single``:
  // float copies made by factor, half the bytes of the iterations' largest operands, which then stay in
  // the core's cache). The sums of the dynamics (A_k, B_k, c_k) are in double either way: x_k+1 =
  // A_k x_k + B_k u_k + c_k holds to double precision for the u_k computed.
  template <typename T>
  void solve_x_t(const std::vector<Eigen::Matrix<T, -1, -1>>& Ym, const std::vector<Eigen::Matrix<T, -1, -1>>& Lm,
                 std::vector<Eigen::Matrix<T, -1, 1>>& vm, Eigen::Matrix<T, -1, 1>& q1, Eigen::Matrix<T, -1, 1>& q2,
                 Eigen::Matrix<T, -1, 1>& xw, const Vec& x0, const Vec& c, VectorXd& out) {
    p = g.segment(woff[N], nx);
    for (int k = N - 1; k >= 0; --k) {
      const int o = woff[k], nuk = nu[k];
      s = p + Pc[k];
      if (k > 0) p = g.segment(o, nx);
      if (nuk > 0) {
        auto qu = ru.head(nuk);
        qu = g.segment(o + nx, nuk);
        flat_mtv_add(B[k].mat, B_col[k].data(), s.data(), qu.data());   // q_u
        auto qt = q1.head(nuk);
        qt = qu.template cast<T>();
        vm[k].noalias() = Lm[k] * qt;   // Li_k is lower triangular; as a full product (faster here)
        if (k > 0) {
          xw.noalias() = Ym[k].transpose() * vm[k];
          p -= xw.template cast<double>();
        }
      }
      if (k > 0) flat_mtv_add(A[k].mat, A_col[k].data(), s.data(), p.data());
    }
    out.segment(0, nx) = x0;
    double* o_ = out.data();
    for (int k = 0; k < N; ++k) {
      const int o = woff[k], nuk = nu[k];
      out.segment(woff[k + 1], nx) = c.segment(k * nx, nx);
      flat_mv_add(A[k].mat, A_col[k].data(), o_ + o, o_ + woff[k + 1]);
      if (nuk > 0) {
        xw = out.segment(o, nx).template cast<T>();
        auto r = q1.head(nuk);
        r = vm[k];
        r.noalias() += Ym[k] * xw;
        auto ut = q2.head(nuk);
        ut.noalias() = Lm[k].transpose() * r;
        out.segment(o + nx, nuk) = -ut.template cast<double>();
        flat_mv_add(B[k].mat, B_col[k].data(), o_ + o + nx, o_ + woff[k + 1]);
      }
    }
  }

  void solve_x(const Vec& x0, const Vec& c, VectorXd& out) {
    if (single)
      solve_x_t<float>(Yf, Lif, vf, qf1, qf2, xf, x0, c, out);
    else
      solve_x_t<double>(Y, Li, v, qd1, qd2, xd, x0, c, out);
  }

  // out = S w: the block rows, the single-entry rows, the padded segments (contiguous dot products)
  void stage_values(const VectorXd& ww, VectorXd& out) const {
    for (int k = 0; k <= N; ++k) {
      if (m[k] == 0) continue;
      const Segs& G = S_segs[k];
      const double* vp = G.val.data();
      const double* x = ww.data() + woff[k];
      double* o = out.data() + roff[k];
      const int* rp = G.row_ptr.data();
      const int* off = G.off.data();
      const int* len = G.len.data();
      const int* col = G.col.data();
      const int nr = (int)G.rows.size();
      for (int i = 0; i < nr; ++i) {
        double a = 0.0;
        for (int j = rp[i]; j < rp[i + 1]; ++j) {
          const double* xx = x + col[j];
          a += len[j] == 1 ? vp[off[j]] * xx[0] : contiguous_dot(vp + off[j], xx, len[j]);
        }
        o[G.rows[i]] = a;
      }
      const int n1 = (int)G.one_row.size();
      const int* r1 = G.one_row.data();
      const int* c1 = G.one_col.data();
      const double* v1 = G.one_val.data();
      for (int i = 0; i < n1; ++i) o[r1[i]] = v1[i] * x[c1[i]];
      const std::vector<int>& dr = dense_rows[k];
      if (!dr.empty()) {
        auto d = dwork.head((Eigen::Index)dr.size());
        d.noalias() = G.blk * Eigen::Map<const VectorXd>(x, ns(k));
        for (size_t i = 0; i < dr.size(); ++i) o[dr[i]] = d[i];
      }
    }
  }

  // out += S^T y, the same three ways (contiguous axpys on the segments)
  void stage_values_t_add(const VectorXd& yy, VectorXd& out) const {
    for (int k = 0; k <= N; ++k) {
      if (m[k] == 0) continue;
      const Segs& G = S_segs[k];
      const double* vp = G.val.data();
      const double* yk = yy.data() + roff[k];
      double* o = out.data() + woff[k];
      const int* rp = G.row_ptr.data();
      const int* off = G.off.data();
      const int* len = G.len.data();
      const int* col = G.col.data();
      const int nr = (int)G.rows.size();
      for (int i = 0; i < nr; ++i) {
        const double a = yk[G.rows[i]];
        for (int j = rp[i]; j < rp[i + 1]; ++j) {
          const double* v = vp + off[j];
          double* oo = o + col[j];
          const int n = len[j];
#pragma omp simd
          for (int t = 0; t < n; ++t) oo[t] += a * v[t];
        }
      }
      const int n1 = (int)G.one_row.size();
      const int* r1 = G.one_row.data();
      const int* c1 = G.one_col.data();
      const double* v1 = G.one_val.data();
      for (int i = 0; i < n1; ++i) o[c1[i]] += v1[i] * yk[r1[i]];
      const std::vector<int>& dr = dense_rows[k];
      if (!dr.empty()) {
        auto d = dwork.head((Eigen::Index)dr.size());
        for (size_t i = 0; i < dr.size(); ++i) d[i] = yk[dr[i]];
        Eigen::Map<VectorXd>(o, ns(k)).noalias() += G.blk.transpose() * d;
      }
    }
  }

  double dynamics_res(const Vec& x0, const Vec& c, const VectorXd& ww) {
    double r = (ww.segment(0, nx) - x0).cwiseAbs().maxCoeff();
    for (int k = 0; k < N; ++k) {
      s = c.segment(k * nx, nx) - ww.segment(woff[k + 1], nx);
      csc_mv_add(A[k].mat, ww.data() + woff[k], s.data());
      if (nu[k] > 0) csc_mv_add(B[k].mat, ww.data() + woff[k] + nx, s.data());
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
    tmp = h;
    for (int k = 0; k <= N; ++k) {
      csc_mv_add(H[k].mat, ww.data() + woff[k], tmp.data() + woff[k]);
    }
    stage_values_t_add(yy, tmp);   // + S^T y
    lam = tmp.segment(woff[N], nx);
    double r = 0.0;
    for (int k = N - 1; k >= 0; --k) {
      if (nu[k] > 0) {
        auto rk = ru.head(nu[k]);
        rk = tmp.segment(woff[k] + nx, nu[k]);
        csc_mtv_add(B[k].mat, lam.data(), rk.data());
        r = std::max(r, rk.cwiseAbs().maxCoeff());
      }
      s = tmp.segment(woff[k], nx);
      csc_mtv_add(A[k].mat, lam.data(), s.data());
      lam = s;
    }
    return r;
  }

  // returns (w, y, z, history (iters x 3: primal, dual, dynamics; empty unless record), primal, dual, dynamics)
  std::tuple<VectorXd, VectorXd, VectorXd, MatrixXd, double, double, double> solve(
      const Vec& x0, const Vec& c, const Vec& h, const Vec& lo, const Vec& up, const Vec& w0, const Vec& y0,
      int iters, double alpha, bool record) {
    std::lock_guard<std::mutex> lock(mtx);
    if (!factored) throw std::runtime_error("solve: call factor first");
    if (x0.size() != nx || c.size() != (Eigen::Index)N * nx || h.size() != n_w || lo.size() != n_rows ||
        up.size() != n_rows || w0.size() != n_w || y0.size() != n_rows)
      throw std::invalid_argument(
          "solve: wrong vector sizes (expected x0 " + std::to_string(nx) + ", c " + std::to_string(N * nx) + ", h " +
          std::to_string(n_w) + ", lo/up " + std::to_string(n_rows) + ", w0 " + std::to_string(n_w) + ", y0 " +
          std::to_string(n_rows) + "; got " + std::to_string(x0.size()) + ", " + std::to_string(c.size()) + ", " +
          std::to_string(h.size()) + ", " + std::to_string(lo.size()) + "/" + std::to_string(up.size()) + ", " +
          std::to_string(w0.size()) + ", " + std::to_string(y0.size()) + ")");
    if (iters < 0) throw std::invalid_argument("solve: iters must be >= 0");
    if (!(alpha > 0.0 && alpha < 2.0)) throw std::invalid_argument("solve: alpha must be in (0, 2)");
    for (int k = 0; k < N; ++k) Pc[k].noalias() = P[k + 1] * c.segment(k * nx, nx);
    // warm start: roll the inputs of w0 out from x0 (dynamically feasible), z = S w, y = y0
    w.segment(0, nx) = x0;
    for (int k = 0; k < N; ++k) {
      w.segment(woff[k + 1], nx) = c.segment(k * nx, nx);
      csc_mv_add(A[k].mat, w.data() + woff[k], w.data() + woff[k + 1]);
      if (nu[k] > 0) {
        w.segment(woff[k] + nx, nu[k]) = w0.segment(woff[k] + nx, nu[k]);
        csc_mv_add(B[k].mat, w.data() + woff[k] + nx, w.data() + woff[k + 1]);
      }
    }
    y = y0;
    stage_values(w, z);
    MatrixXd hist(record ? iters : 0, 3);
#ifdef WBMPC_CHECK_NO_MALLOC
    Eigen::internal::set_is_malloc_allowed(false);
#endif
    for (int it = 0; it < iters; ++it) {
      t = y - rho.cwiseProduct(z);
      g = h - sigma * w;
      stage_values_t_add(t, g);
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
#ifdef WBMPC_CHECK_NO_MALLOC
    Eigen::internal::set_is_malloc_allowed(true);
#endif
    return {w, y, z, hist, pr, dr, dy};
  }
};

// out[target_i] += source[src_i] * fac_i * dt[dt_idx_i], summed in input order (the NumPy
// ``bincount`` of services/planner/qp/nmpc_stagewise.py): the stagewise QP's matrix values from the
// paper QP's nonzeros, with the fixed index lists built once.
class Scatter {
 public:
  std::vector<int64_t> tgt, src, dti;
  std::vector<double> fac;
  int64_t n_out = 0, n_src = 0, n_dt = 0;

  Scatter(const IndexArray& target, const IndexArray& source, const Vec& factor, const IndexArray& dt_index,
          int64_t n_out_, int64_t n_src_, int64_t n_dt_)
      : tgt(read_index(target, "target")), src(read_index(source, "src")), dti(read_index(dt_index, "dt_idx")),
        fac(factor.data(), factor.data() + factor.size()), n_out(n_out_), n_src(n_src_), n_dt(n_dt_) {
    const size_t n = tgt.size();
    if (src.size() != n || dti.size() != n || fac.size() != n)
      throw std::invalid_argument("Scatter: target, src, fac and dt_idx must have the same length");
    for (size_t i = 0; i < n; ++i) {
      if (tgt[i] < 0 || tgt[i] >= n_out) throw std::invalid_argument("Scatter: target out of range at " + std::to_string(i));
      if (src[i] < 0 || src[i] >= n_src) throw std::invalid_argument("Scatter: src out of range at " + std::to_string(i));
      if (dti[i] < 0 || dti[i] >= n_dt) throw std::invalid_argument("Scatter: dt_idx out of range at " + std::to_string(i));
    }
  }

  VectorXd apply(const Vec& source, const Vec& dt) const {
    if (source.size() != n_src || dt.size() != n_dt)
      throw std::invalid_argument("Scatter.apply: source must have " + std::to_string(n_src) + " and dt " +
                                  std::to_string(n_dt) + " entries");
    VectorXd out = VectorXd::Zero(n_out);
    const double* sp = source.data();
    const double* dp = dt.data();
    double* op = out.data();
    for (size_t i = 0; i < tgt.size(); ++i) {
      const double w = sp[src[i]] * fac[i];
      op[tgt[i]] += w * dp[dti[i]];
    }
    return out;
  }
};

}  // namespace

void bind_site_distances(nb::module_& mod);   // site_distances.cpp

NB_MODULE(wbmpc_native, mod) {
  mod.doc() = "ADMM (OSQP splitting) with a Riccati x-update for stagewise QPs with fixed sparsity patterns (Eigen " +
              std::to_string(EIGEN_WORLD_VERSION) + "." + std::to_string(EIGEN_MAJOR_VERSION) + "." +
              std::to_string(EIGEN_MINOR_VERSION) + ")";
  mod.attr("eigen_version") = std::to_string(EIGEN_WORLD_VERSION) + "." + std::to_string(EIGEN_MAJOR_VERSION) +
                              "." + std::to_string(EIGEN_MINOR_VERSION);
  nb::class_<RiccatiAdmm>(mod, "RiccatiAdmm",
                          "Riccati-ADMM on a fixed sparsity pattern. Patterns: (rows, cols, ptr) per matrix, local "
                          "indices per stage, stages concatenated, ptr = per-stage offsets (A, B: N stages; S, H: "
                          "N + 1). S_k = [C_k D_k] (S_N = C_N); H_k lists both triangles.")
      .def(nb::init<int, int, std::vector<int>, std::vector<int>, const IndexArray&, const IndexArray&,
                    const IndexArray&, const IndexArray&, const IndexArray&, const IndexArray&, const IndexArray&,
                    const IndexArray&, const IndexArray&, const IndexArray&, const IndexArray&, const IndexArray&, bool>(),
           nb::arg("N"), nb::arg("nx"), nb::arg("nu"), nb::arg("m"), nb::arg("A_rows"), nb::arg("A_cols"),
           nb::arg("A_ptr"), nb::arg("B_rows"), nb::arg("B_cols"), nb::arg("B_ptr"), nb::arg("S_rows"),
           nb::arg("S_cols"), nb::arg("S_ptr"), nb::arg("H_rows"), nb::arg("H_cols"), nb::arg("H_ptr"),
           nb::arg("single") = false)
      .def("factor", &RiccatiAdmm::factor, nb::arg("A_vals"), nb::arg("B_vals"), nb::arg("S_vals"),
           nb::arg("H_vals"), nb::arg("rho"), nb::arg("sigma"), nb::call_guard<nb::gil_scoped_release>(),
           "Write the values (pattern order) and run the Riccati factorisation (depends on A, B, S, H, rho, sigma).")
      .def("solve", &RiccatiAdmm::solve, nb::arg("x0"), nb::arg("c"), nb::arg("h"), nb::arg("lo"), nb::arg("up"),
           nb::arg("w0"), nb::arg("y0"), nb::arg("iters"), nb::arg("alpha"), nb::arg("record") = false,
           nb::call_guard<nb::gil_scoped_release>(),
           "Fixed number of ADMM iterations -> (w, y, z, history, primal_res, dual_res, dynamics_res).")
      .def_ro("N", &RiccatiAdmm::N)
      .def_ro("nx", &RiccatiAdmm::nx)
      .def_ro("n_w", &RiccatiAdmm::n_w)
      .def_ro("n_rows", &RiccatiAdmm::n_rows)
      .def_ro("nnz_A", &RiccatiAdmm::nnz_A)
      .def_ro("nnz_B", &RiccatiAdmm::nnz_B)
      .def_ro("nnz_S", &RiccatiAdmm::nnz_S)
      .def_ro("nnz_H", &RiccatiAdmm::nnz_H)
      .def_ro("factored", &RiccatiAdmm::factored)
      .def_ro("single", &RiccatiAdmm::single);
  nb::class_<Scatter>(mod, "Scatter", "out[target] += source[src] * fac * dt[dt_idx], in input order.")
      .def(nb::init<const IndexArray&, const IndexArray&, const Vec&, const IndexArray&, int64_t, int64_t, int64_t>(),
           nb::arg("target"), nb::arg("src"), nb::arg("fac"), nb::arg("dt_idx"), nb::arg("n_out"), nb::arg("n_src"),
           nb::arg("n_dt"))
      .def("apply", &Scatter::apply, nb::arg("source"), nb::arg("dt"), nb::call_guard<nb::gil_scoped_release>());
  bind_site_distances(mod);
}
