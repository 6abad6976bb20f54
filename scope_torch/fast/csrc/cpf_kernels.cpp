// Fused CPU kernels of scope_torch's contact particle filter (CPFGrasp).
//
// One call runs every filter step of every (pose hypothesis, object) row: low-variance
// resampling, the motion model (uniform step, snap to the nearest surface sample), and the
// friction-cone QP cost of each particle, memoised per (row, sample) so that a sample visited
// twice is solved once. The arithmetic mirrors scope_torch/nnls.py (cone projection by
// candidates: interior, faces, edges, apex) and scope_torch/cpf.py (the filter loop); the
// Python side prepares the same inputs as the eager path and checks the results against it
// in tests/test_fast.py. Rows are independent, so the result does not depend on the number
// of threads. Compiled with -ffp-contract=off: no fused multiply-adds the eager path lacks.
#include <torch/extension.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <vector>

namespace {

// Every tensor argument: CPU, contiguous, of the expected dtype (the kernels read raw pointers;
// a wrong call must raise, not read the wrong memory).
void need(const torch::Tensor& t, const char* name, at::ScalarType dtype) {
  TORCH_CHECK(t.device().is_cpu(), "scope_torch.fast: ", name, " must be a CPU tensor");
  TORCH_CHECK(t.is_contiguous(), "scope_torch.fast: ", name, " must be contiguous");
  TORCH_CHECK(t.scalar_type() == dtype, "scope_torch.fast: ", name, " must be ",
              c10::toString(dtype), ", got ", c10::toString(t.scalar_type()));
}

void need_rows(const torch::Tensor& t, const char* name, int64_t rows, int64_t cols) {
  TORCH_CHECK(t.dim() >= 1 && t.size(0) == rows && t.numel() == rows * cols, "scope_torch.fast: ",
              name, " must hold ", rows, " x ", cols, " values, got shape ", t.sizes());
}

template <typename T>
struct Cone {
  int nf;
  const T* E;    // (3, nf) edges in the contact frame
  const T* nrm;  // (3, nf) inward face normals
};

// The QP  min_{f in cone} (w - G f)^T diag(W) (w - G f),  G = [Rc; [r]x Rc]  for one contact.
// Writes the optimal force (contact frame) to f and returns the cost, from the residual.
template <typename T>
T cone_fit(const T* Rc, const T* r, const T* w, const T* W, const Cone<T>& K, T* f) {
  const T tiny = std::numeric_limits<T>::min();
  // G (6 x 3): rows 0..2 = Rc, rows 3..5 = r x (column j of Rc)
  T G[6][3];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) G[i][j] = Rc[3 * i + j];
  for (int j = 0; j < 3; ++j) {
    const T cx = Rc[j], cy = Rc[3 + j], cz = Rc[6 + j];
    G[3][j] = r[1] * cz - r[2] * cy;
    G[4][j] = r[2] * cx - r[0] * cz;
    G[5][j] = r[0] * cy - r[1] * cx;
  }
  T M[3][3] = {{0, 0, 0}, {0, 0, 0}, {0, 0, 0}};
  T c[3] = {0, 0, 0};
  for (int k = 0; k < 6; ++k) {
    const T wg0 = W[k] * G[k][0], wg1 = W[k] * G[k][1], wg2 = W[k] * G[k][2];
    M[0][0] += wg0 * G[k][0];
    M[0][1] += wg0 * G[k][1];
    M[0][2] += wg0 * G[k][2];
    M[1][1] += wg1 * G[k][1];
    M[1][2] += wg1 * G[k][2];
    M[2][2] += wg2 * G[k][2];
    c[0] += wg0 * w[k];
    c[1] += wg1 * w[k];
    c[2] += wg2 * w[k];
  }
  // f* = M^-1 c by LDL^T (pivots clamped at tiny, as nnls._ldl3)
  const T d0 = std::max(M[0][0], tiny);
  const T l10 = M[0][1] / d0, l20 = M[0][2] / d0;
  const T d1r = M[1][1] - l10 * M[0][1];
  const T d1 = std::max(d1r, tiny);
  const T t = M[1][2] - l20 * M[0][1];
  const T l21 = t / d1;
  const T d2r = M[2][2] - l20 * M[0][2] - l21 * t;
  const T d2 = std::max(d2r, tiny);
  const T piv = std::min(std::min(M[0][0], d1r), d2r);
  const T y1 = c[1] - l10 * c[0];
  const T y2 = c[2] - l20 * c[0] - l21 * y1;
  const T fs2 = y2 / d2;
  const T fs1 = y1 / d1 - l21 * fs2;
  const T fs0 = c[0] / d0 - l10 * fs1 - l20 * fs2;
  const int nf = K.nf;
  bool interior = piv - tiny >= 0;
  for (int i = 0; interior && i < nf; ++i)
    interior = K.nrm[i] * fs0 + K.nrm[nf + i] * fs1 + K.nrm[2 * nf + i] * fs2 >= 0;
  if (interior) {
    f[0] = fs0;
    f[1] = fs1;
    f[2] = fs2;
  } else {
    // faces (e_i, e_{i+1}) then edges, the valid one of largest gain (first on ties); apex 0
    T p[16], q[16], s[16], ip[16];
    T ME[3][16];
    for (int i = 0; i < nf; ++i) {
      const T e0 = K.E[i], e1 = K.E[nf + i], e2 = K.E[2 * nf + i];
      ME[0][i] = M[0][0] * e0 + M[0][1] * e1 + M[0][2] * e2;
      ME[1][i] = M[0][1] * e0 + M[1][1] * e1 + M[1][2] * e2;
      ME[2][i] = M[0][2] * e0 + M[1][2] * e1 + M[2][2] * e2;
      p[i] = e0 * ME[0][i] + e1 * ME[1][i] + e2 * ME[2][i];
      s[i] = e0 * c[0] + e1 * c[1] + e2 * c[2];
      ip[i] = T(1) / std::max(p[i], tiny);
    }
    for (int i = 0; i < nf; ++i) {
      const int j = i + 1 == nf ? 0 : i + 1;
      q[i] = K.E[j] * ME[0][i] + K.E[nf + j] * ME[1][i] + K.E[2 * nf + j] * ME[2][i];
    }
    T best = -1;
    int kind = 0, bi = 0;  // 0 apex, 1 face, 2 edge
    T bb1 = 0, bb2 = 0;
    for (int i = 0; i < nf; ++i) {
      const int j = i + 1 == nf ? 0 : i + 1;
      const T lf = q[i] * ip[i];
      const T dd = p[j] - lf * q[i];
      const T yy = s[j] - lf * s[i];
      const T b2 = yy / std::max(dd, tiny);
      const T b1 = (s[i] - q[i] * b2) * ip[i];
      if (b1 >= 0 && b2 >= 0 && dd - 2 * tiny >= 0) {
        const T gain = yy * b2 + s[i] * (s[i] * ip[i]);
        if (gain > best) {
          best = gain;
          kind = 1;
          bi = i;
          bb1 = b1;
          bb2 = b2;
        }
      }
    }
    for (int i = 0; i < nf; ++i) {
      const T a = std::max(s[i], T(0)) * ip[i];
      const T gain = a * s[i];
      if (gain > best) {
        best = gain;
        kind = a > 0 ? 2 : 0;
        bi = i;
        bb1 = a;
      }
    }
    f[0] = f[1] = f[2] = 0;
    if (kind == 1) {
      const int j = bi + 1 == nf ? 0 : bi + 1;
      for (int a = 0; a < 3; ++a) f[a] = bb1 * K.E[a * nf + bi] + bb2 * K.E[a * nf + j];
    } else if (kind == 2) {
      for (int a = 0; a < 3; ++a) f[a] = bb1 * K.E[a * nf + bi];
    }
  }
  T cost = 0;
  for (int k = 0; k < 6; ++k) {
    const T rk = w[k] - (G[k][0] * f[0] + G[k][1] * f[1] + G[k][2] * f[2]);
    cost += W[k] * rk * rk;
  }
  return cost;
}

// Contact frame and point of region sample s under a row's pose hypothesis (R_eo, p_eo).
template <typename T>
inline void contact_in_ee(const T* R, const T* p, const T* F, const T* q, T* Rc, T* r) {
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j)
      Rc[3 * i + j] = R[3 * i] * F[j] + R[3 * i + 1] * F[3 + j] + R[3 * i + 2] * F[6 + j];
    r[i] = (R[3 * i] * q[0] + R[3 * i + 1] * q[1] + R[3 * i + 2] * q[2]) + p[i];
  }
}

template <typename T>
struct Snapper {
  const T* pts;          // (R, 3)
  const T* neg_lo;       // (n_obj, 3): -lo / cell
  const T* top;          // (n_obj, 3): dims - 1
  const double* strides; // (n_obj, 3)
  const double* cstart;  // (n_obj,)
  const int64_t* cell_nearest;
  const int64_t* knn;    // (R, k)
  int64_t k;
  T inv_cell;

  int64_t snap(const T* x, int64_t o) const {
    double flat = cstart[o];
    for (int a = 0; a < 3; ++a) {
      T u = std::nearbyint(neg_lo[3 * o + a] + inv_cell * x[a]);
      u = std::min(std::max(u, T(0)), top[3 * o + a]);
      flat += double(u) * strides[3 * o + a];
    }
    const int64_t* cand = knn + cell_nearest[int64_t(flat)] * k;
    int64_t best = cand[0];
    T bd = std::numeric_limits<T>::infinity();
    for (int64_t m = 0; m < k; ++m) {
      const T* pc = pts + 3 * cand[m];
      const T dx = pc[0] - x[0], dy = pc[1] - x[1], dz = pc[2] - x[2];
      const T d = dx * dx + dy * dy + dz * dz;
      if (d < bd) {
        bd = d;
        best = cand[m];
      }
    }
    return best;
  }
};

template <typename T>
void normalise(T* logit, T* log_w, int64_t N) {
  T mx = -std::numeric_limits<T>::infinity();
  for (int64_t j = 0; j < N; ++j) mx = std::max(mx, logit[j]);
  T sum = 0;
  for (int64_t j = 0; j < N; ++j) {
    logit[j] -= mx;
    sum += std::exp(logit[j]);
  }
  const T lse = std::log(sum);
  for (int64_t j = 0; j < N; ++j) log_w[j] = logit[j] - lse;
}

template <typename T>
void filter_rows(const torch::Tensor& pts_t, const torch::Tensor& frames_t,
                 const torch::Tensor& E_t, const torch::Tensor& nrm_t,
                 const torch::Tensor& neg_lo_t, const torch::Tensor& top_t,
                 const torch::Tensor& strides_t, const torch::Tensor& cstart_t,
                 const torch::Tensor& cell_nearest_t, const torch::Tensor& knn_t,
                 double inv_cell, const torch::Tensor& start_t, const torch::Tensor& size_t_,
                 const torch::Tensor& obj_t, const torch::Tensor& R_t, const torch::Tensor& p_t,
                 const torch::Tensor& w_t, const torch::Tensor& W_t, torch::Tensor& idx_t,
                 const torch::Tensor& off_t, const torch::Tensor& pos_t, double spread,
                 double qp_scale, bool move, torch::Tensor& force_t, torch::Tensor& cost_t,
                 torch::Tensor& logw_t) {
  const int64_t rows = idx_t.size(0), N = idx_t.size(1), S = pos_t.size(0);
  const T* pts = pts_t.data_ptr<T>();
  const T* frames = frames_t.data_ptr<T>();
  Cone<T> K{int(E_t.size(1)), E_t.data_ptr<T>(), nrm_t.data_ptr<T>()};
  Snapper<T> sn{pts, neg_lo_t.data_ptr<T>(), top_t.data_ptr<T>(), strides_t.data_ptr<double>(),
                cstart_t.data_ptr<double>(), cell_nearest_t.data_ptr<int64_t>(),
                knn_t.data_ptr<int64_t>(), knn_t.size(1), T(inv_cell)};
  const int64_t* start = start_t.data_ptr<int64_t>();
  const int64_t* size = size_t_.data_ptr<int64_t>();
  const int64_t* obj = obj_t.data_ptr<int64_t>();
  const T* Rr = R_t.data_ptr<T>();
  const T* pr = p_t.data_ptr<T>();
  const T* wr = w_t.data_ptr<T>();
  const T* Wr = W_t.data_ptr<T>();
  int64_t* idx_all = idx_t.data_ptr<int64_t>();
  const T* off = off_t.data_ptr<T>();
  const T* pos = pos_t.data_ptr<T>();
  T* force = force_t.data_ptr<T>();
  T* cost_out = cost_t.data_ptr<T>();
  T* logw_out = logw_t.data_ptr<T>();
  int64_t max_size = 0;
  for (int64_t o = 0; o < start_t.size(0); ++o) max_size = std::max(max_size, size[o]);
  const T sp = T(spread), qs = T(qp_scale);

  at::parallel_for(0, rows, 1, [&](int64_t r0, int64_t r1) {
    std::vector<T> memo(max_size);
    std::vector<char> known(max_size);
    std::vector<T> logit(N), log_w(N), cdf(N);
    std::vector<int64_t> idx(N), prev(N);
    T Rc[9], rp[3], f[3];
    for (int64_t row = r0; row < r1; ++row) {
      const int64_t o = obj[row], st = start[o];
      const T* R = Rr + 9 * row;
      const T* p = pr + 3 * row;
      const T* w = wr + 6 * row;
      const T* W = Wr + 6 * row;
      std::fill(known.begin(), known.begin() + size[o], 0);
      for (int64_t j = 0; j < N; ++j) {
        idx[j] = idx_all[row * N + j];
        log_w[j] = 0;
      }
      for (int64_t step = 0; step < S; ++step) {
        if (step > 0) {  // systematic resampling: cdf of the weights, searchsorted(right)
          T acc = 0;
          for (int64_t j = 0; j < N; ++j) {
            acc += std::exp(log_w[j]);
            cdf[j] = acc;
          }
          const T tot = cdf[N - 1];
          for (int64_t j = 0; j < N; ++j) cdf[j] = cdf[j] / tot;
          prev = idx;
          const T* ps = pos + (step * rows + row) * N;
          for (int64_t j = 0; j < N; ++j) {
            const int64_t pick = std::upper_bound(cdf.begin(), cdf.end(), ps[j]) - cdf.begin();
            idx[j] = prev[std::min(pick, N - 1)];
          }
        }
        if (move) {
          const T* os = off + ((step * rows + row) * N) * 3;
          for (int64_t j = 0; j < N; ++j) {
            const T* q = pts + 3 * idx[j];
            const T x[3] = {q[0] + os[3 * j], q[1] + os[3 * j + 1], q[2] + os[3 * j + 2]};
            idx[j] = sn.snap(x, o);
          }
        }
        const bool last = step == S - 1;
        for (int64_t j = 0; j < N; ++j) {
          const int64_t s = idx[j];
          T cst;
          if (!last && known[s - st]) {
            cst = memo[s - st];
          } else {
            contact_in_ee(R, p, frames + 9 * s, pts + 3 * s, Rc, rp);
            cst = cone_fit(Rc, rp, w, W, K, f);
            memo[s - st] = cst;
            known[s - st] = 1;
            if (last) {
              T* fo = force + (row * N + j) * 3;
              fo[0] = f[0];
              fo[1] = f[1];
              fo[2] = f[2];
              cost_out[row * N + j] = cst;
            }
          }
          logit[j] = sp * cst / qs;
        }
        normalise(logit.data(), log_w.data(), N);
      }
      for (int64_t j = 0; j < N; ++j) {
        idx_all[row * N + j] = idx[j];
        logw_out[row * N + j] = log_w[j];
      }
    }
  });
}

std::vector<torch::Tensor> cpf_filter(
    torch::Tensor pts, torch::Tensor frames, torch::Tensor E, torch::Tensor nrm,
    torch::Tensor neg_lo, torch::Tensor top, torch::Tensor strides, torch::Tensor cstart,
    torch::Tensor cell_nearest, torch::Tensor knn, double inv_cell, torch::Tensor start,
    torch::Tensor size, torch::Tensor obj, torch::Tensor R, torch::Tensor p, torch::Tensor w,
    torch::Tensor W, torch::Tensor idx0, torch::Tensor off, torch::Tensor pos, double spread,
    double qp_scale, bool move) {
  const auto ft = w.scalar_type();
  const auto L = torch::kLong;
  const int64_t rows = idx0.size(0), N = idx0.size(1), S = pos.size(0), R_ = pts.size(0);
  const int64_t n_obj = start.size(0), nf = E.size(1);
  for (auto [t, n] : {std::pair{pts, "pts"}, {frames, "frames"}, {E, "E"}, {nrm, "nrm"},
                      {neg_lo, "neg_lo"}, {top, "top"}, {R, "R"}, {p, "p"}, {w, "w"}, {W, "W"},
                      {off, "offsets"}, {pos, "positions"}})
    need(t, n, ft);
  for (auto [t, n] : {std::pair{strides, "strides"}, {cstart, "cell_start"}})
    need(t, n, torch::kDouble);
  for (auto [t, n] : {std::pair{cell_nearest, "cell_nearest"}, {knn, "knn"}, {start, "start"},
                      {size, "size"}, {obj, "obj"}, {idx0, "idx"}})
    need(t, n, L);
  TORCH_CHECK(idx0.dim() == 2 && nf >= 3 && nf <= 16, "scope_torch.fast: bad idx or cone");
  need_rows(pts, "pts", R_, 3);
  need_rows(frames, "frames", R_, 9);
  need_rows(knn, "knn", R_, knn.size(1));
  need_rows(E, "E", 3, nf);
  need_rows(nrm, "nrm", 3, nf);
  for (auto [t, n, c] : {std::tuple{neg_lo, "neg_lo", 3}, {top, "top", 3}, {strides, "strides", 3},
                         {cstart, "cell_start", 1}, {size, "size", 1}})
    need_rows(t, n, n_obj, c);
  for (auto [t, n, c] : {std::tuple{R, "R", 9}, {p, "p", 3}, {w, "w", 6}, {W, "W", 6},
                         {obj, "obj", 1}})
    need_rows(t, n, rows, c);
  TORCH_CHECK(off.numel() == S * rows * N * 3 && pos.numel() == S * rows * N,
              "scope_torch.fast: offsets/positions must be (steps, rows, N[, 3])");
  TORCH_CHECK(obj.numel() == 0 || (obj.min().item<int64_t>() >= 0 &&
                                   obj.max().item<int64_t>() < n_obj),
              "scope_torch.fast: obj out of range");
  TORCH_CHECK(idx0.numel() == 0 || (idx0.min().item<int64_t>() >= 0 &&
                                    idx0.max().item<int64_t>() < R_),
              "scope_torch.fast: idx out of range");
  torch::Tensor idx = idx0.clone();
  const auto opts = w.options();
  torch::Tensor force = torch::zeros({idx.size(0), idx.size(1), 3}, opts);
  torch::Tensor cost = torch::zeros({idx.size(0), idx.size(1)}, opts);
  torch::Tensor logw = torch::zeros({idx.size(0), idx.size(1)}, opts);
  AT_DISPATCH_FLOATING_TYPES(w.scalar_type(), "cpf_filter", [&] {
    filter_rows<scalar_t>(pts, frames, E, nrm, neg_lo, top, strides, cstart, cell_nearest, knn,
                          inv_cell, start, size, obj, R, p, w, W, idx, off, pos, spread, qp_scale,
                          move, force, cost, logw);
  });
  return {idx, force, cost, logw};
}

// The QP cost of every sample of one region under every row's hypothesis: (rows, R).
torch::Tensor cost_table(torch::Tensor pts, torch::Tensor frames, torch::Tensor E,
                         torch::Tensor nrm, torch::Tensor R, torch::Tensor p, torch::Tensor w,
                         torch::Tensor W) {
  const int64_t rows = R.size(0), n = pts.size(0);
  for (auto [t, nm] : {std::pair{pts, "pts"}, {frames, "frames"}, {E, "E"}, {nrm, "nrm"},
                       {R, "R"}, {p, "p"}, {w, "w"}, {W, "W"}})
    need(t, nm, w.scalar_type());
  TORCH_CHECK(E.dim() == 2 && E.size(1) >= 3 && E.size(1) <= 16, "scope_torch.fast: bad cone");
  need_rows(pts, "pts", n, 3);
  need_rows(frames, "frames", n, 9);
  for (auto [t, nm, c] : {std::tuple{R, "R", 9}, {p, "p", 3}, {w, "w", 6}, {W, "W", 6}})
    need_rows(t, nm, rows, c);
  torch::Tensor out = torch::empty({rows, n}, w.options());
  AT_DISPATCH_FLOATING_TYPES(w.scalar_type(), "cost_table", [&] {
    using T = scalar_t;
    const T* P = pts.data_ptr<T>();
    const T* F = frames.data_ptr<T>();
    Cone<T> K{int(E.size(1)), E.data_ptr<T>(), nrm.data_ptr<T>()};
    const T* Rr = R.data_ptr<T>();
    const T* pr = p.data_ptr<T>();
    const T* wr = w.data_ptr<T>();
    const T* Wr = W.data_ptr<T>();
    T* o = out.data_ptr<T>();
    at::parallel_for(0, rows * n, 256, [&](int64_t b, int64_t e) {
      T Rc[9], rp[3], f[3];
      for (int64_t i = b; i < e; ++i) {
        const int64_t row = i / n, s = i % n;
        contact_in_ee(Rr + 9 * row, pr + 3 * row, F + 9 * s, P + 3 * s, Rc, rp);
        o[i] = cone_fit(Rc, rp, wr + 6 * row, Wr + 6 * row, K, f);
      }
    });
  });
  return out;
}

// Friction-cone NNLS for contacts given by frame and point (the hot-loop form of
// nnls.cone_nnls_from_frame, no autograd): (force (B, 3), cost (B,)).
std::vector<torch::Tensor> cone_fit_frames(torch::Tensor R, torch::Tensor p, torch::Tensor E,
                                           torch::Tensor nrm, torch::Tensor w, torch::Tensor W) {
  const int64_t B = R.size(0);
  for (auto [t, nm] : {std::pair{R, "R"}, {p, "p"}, {E, "E"}, {nrm, "nrm"}, {w, "w"}, {W, "W"}})
    need(t, nm, w.scalar_type());
  TORCH_CHECK(E.dim() == 2 && E.size(1) >= 3 && E.size(1) <= 16, "scope_torch.fast: bad cone");
  for (auto [t, nm, c] : {std::tuple{R, "R", 9}, {p, "p", 3}, {w, "w", 6}, {W, "W", 6}})
    need_rows(t, nm, B, c);
  torch::Tensor force = torch::empty({B, 3}, w.options());
  torch::Tensor cost = torch::empty({B}, w.options());
  AT_DISPATCH_FLOATING_TYPES(w.scalar_type(), "cone_fit_frames", [&] {
    using T = scalar_t;
    Cone<T> K{int(E.size(1)), E.data_ptr<T>(), nrm.data_ptr<T>()};
    const T* Rr = R.data_ptr<T>();
    const T* pr = p.data_ptr<T>();
    const T* wr = w.data_ptr<T>();
    const T* Wr = W.data_ptr<T>();
    T* fo = force.data_ptr<T>();
    T* co = cost.data_ptr<T>();
    at::parallel_for(0, B, 1024, [&](int64_t b, int64_t e) {
      for (int64_t i = b; i < e; ++i)
        co[i] = cone_fit(Rr + 9 * i, pr + 3 * i, wr + 6 * i, Wr + 6 * i, K, fo + 3 * i);
    });
  });
  return {force, cost};
}


// torch.lerp's CPU formula (two-sided, exact at both ends).
template <typename T>
inline T lerp(T a, T b, T w) {
  return std::abs(w) < T(0.5) ? a + w * (b - a) : b - (b - a) * (T(1) - w);
}

// The trilinear SDF of an object's grid (objects.ObjectModel._interpolate, no gradient).
template <typename T>
struct Grid {
  const float* values;  // flat grid, float32
  T lo[3], hi[3], top[3];
  int64_t strides[3];
  T inv_h;

  T operator()(const T* p) const {
    T q[3], t[3];
    int64_t base = 0;
    T out2 = 0;
    for (int a = 0; a < 3; ++a) {
      q[a] = std::min(std::max(p[a], lo[a]), hi[a]);
      const T u = (q[a] - lo[a]) * inv_h;
      const T i0 = std::min(std::max(std::floor(u), T(0)), top[a]);
      t[a] = u - i0;
      base += int64_t(i0) * strides[a];
      const T dd = p[a] - q[a];
      out2 += dd * dd;
    }
    T c[8];
    for (int a = 0; a < 2; ++a)
      for (int b = 0; b < 2; ++b)
        for (int k = 0; k < 2; ++k)
          c[4 * a + 2 * b + k] = T(values[base + a * strides[0] + b * strides[1] + k * strides[2]]);
    T cz[4];
    for (int ab = 0; ab < 4; ++ab) cz[ab] = lerp(c[2 * ab], c[2 * ab + 1], t[2]);
    const T cy0 = lerp(cz[0], cz[1], t[1]), cy1 = lerp(cz[2], cz[3], t[1]);
    T d = lerp(cy0, cy1, t[0]);
    if (out2 > 0) d = d + std::sqrt(out2);
    return d;
  }
};

template <typename T>
Grid<T> make_grid(const torch::Tensor& grid, const torch::Tensor& glo, const torch::Tensor& ghi,
                  const torch::Tensor& gtop, const std::vector<int64_t>& strides, double inv_h) {
  Grid<T> g;
  g.values = grid.data_ptr<float>();
  for (int a = 0; a < 3; ++a) {
    g.lo[a] = glo.data_ptr<T>()[a];
    g.hi[a] = ghi.data_ptr<T>()[a];
    g.top[a] = gtop.data_ptr<T>()[a];
    g.strides[a] = strides[a];
  }
  g.inv_h = T(inv_h);
  return g;
}

// Row a of a row-major rigid transform M (4, 4) applied to x: (R x)_a + t_a.
template <typename T>
inline T apply_row(const T* M, const T* x, int a) {
  return (x[0] * M[4 * a] + x[1] * M[4 * a + 1] + x[2] * M[4 * a + 2]) + M[4 * a + 3];
}

void need_grid(const torch::Tensor& grid, const torch::Tensor& glo, const torch::Tensor& ghi,
               const torch::Tensor& gtop, const std::vector<int64_t>& strides,
               at::ScalarType ft) {
  need(grid, "grid", torch::kFloat);
  for (auto [t, n] : {std::pair{glo, "grid lo"}, {ghi, "grid hi"}, {gtop, "grid top"}}) {
    need(t, n, ft);
    TORCH_CHECK(t.numel() == 3, "scope_torch.fast: ", n, " must have 3 values");
  }
  TORCH_CHECK(strides.size() == 3, "scope_torch.fast: grid strides must have 3 values");
  // the last cell's far corner must lie inside the grid
  int64_t far = 0;
  for (int a = 0; a < 3; ++a) {
    const double t = gtop.to(torch::kDouble).data_ptr<double>()[a];
    far += (int64_t(t) + 1) * strides[a];
  }
  TORCH_CHECK(far < grid.numel(), "scope_torch.fast: grid top/strides exceed the grid");
}

void need_clusters(const torch::Tensor& centres, const torch::Tensor& radii,
                   const torch::Tensor& members, const torch::Tensor& counts, int64_t M,
                   at::ScalarType ft) {
  const int64_t C = centres.size(0);
  need(centres, "centres", ft);
  need(radii, "radii", ft);
  need(members, "members", torch::kLong);
  need(counts, "counts", torch::kLong);
  if (C == 0) return;
  need_rows(centres, "centres", C, 3);
  need_rows(radii, "radii", C, 1);
  need_rows(counts, "counts", C, 1);
  TORCH_CHECK(members.dim() == 2 && members.size(0) == C, "scope_torch.fast: members (C, P)");
  TORCH_CHECK(counts.max().item<int64_t>() <= members.size(1) && counts.min().item<int64_t>() >= 0,
              "scope_torch.fast: counts exceed the members table");
  TORCH_CHECK(members.min().item<int64_t>() >= 0 && members.max().item<int64_t>() < M,
              "scope_torch.fast: member index out of range");
}

// Per placement T_rel (S, 4, 4): the summed weights of the points whose SDF is below
// `threshold`, visiting only the clusters whose bounding sphere comes near the padded box
// [blo, bhi] and only their points inside it (losses.PointClusters.area_below).
torch::Tensor area_below(torch::Tensor T_rel, torch::Tensor pts, torch::Tensor weights,
                         torch::Tensor centres, torch::Tensor radii, torch::Tensor members,
                         torch::Tensor counts, torch::Tensor place_mask, torch::Tensor grid,
                         torch::Tensor glo, torch::Tensor ghi, torch::Tensor gtop,
                         std::vector<int64_t> strides, double inv_h, torch::Tensor blo,
                         torch::Tensor bhi, double threshold, double lip) {
  const auto ft = T_rel.scalar_type();
  need(T_rel, "T_rel", ft);
  need(pts, "pts", ft);
  need(weights, "weights", ft);
  need(blo, "box lo", ft);
  need(bhi, "box hi", ft);
  need_rows(T_rel, "T_rel", T_rel.size(0), 16);
  need_rows(pts, "pts", pts.size(0), 3);
  need_rows(weights, "weights", pts.size(0), 1);
  TORCH_CHECK(blo.numel() == 3 && bhi.numel() == 3, "scope_torch.fast: box bounds need 3 values");
  need_grid(grid, glo, ghi, gtop, strides, ft);
  need_clusters(centres, radii, members, counts, pts.size(0), ft);
  TORCH_CHECK(centres.size(0) > 0, "scope_torch.fast: area_below needs clusters");
  if (place_mask.numel() > 0) {
    need(place_mask, "mask", torch::kBool);
    TORCH_CHECK(place_mask.numel() == T_rel.size(0), "scope_torch.fast: one mask entry per placement");
  }
  const int64_t S = T_rel.size(0), C = centres.size(0), P = members.size(1);
  torch::Tensor out = torch::zeros({S}, T_rel.options());
  AT_DISPATCH_FLOATING_TYPES(T_rel.scalar_type(), "area_below", [&] {
    using T = scalar_t;
    const Grid<T> g = make_grid<T>(grid, glo, ghi, gtop, strides, inv_h);
    const T* Tr = T_rel.data_ptr<T>();
    const T* X = pts.data_ptr<T>();
    const T* wt = weights.data_ptr<T>();
    const T* cen = centres.data_ptr<T>();
    const T* rad = radii.data_ptr<T>();
    const int64_t* mem = members.data_ptr<int64_t>();
    const int64_t* cnt = counts.data_ptr<int64_t>();
    const bool use_mask = place_mask.numel() > 0;
    const bool* pm = use_mask ? place_mask.data_ptr<bool>() : nullptr;
    const T* lo = blo.data_ptr<T>();
    const T* hi = bhi.data_ptr<T>();
    const T thr = T(threshold);
    T* o = out.data_ptr<T>();
    at::parallel_for(0, S, 8, [&](int64_t s0, int64_t s1) {
      for (int64_t s = s0; s < s1; ++s) {
        if (use_mask && !pm[s]) continue;
        const T* M = Tr + 16 * s;
        T acc = 0;
        for (int64_t c = 0; c < C; ++c) {
          const T* x = cen + 3 * c;
          T gap2 = 0;
          for (int a = 0; a < 3; ++a) {
            const T y = apply_row(M, x, a);
            const T gp = std::max(lo[a] - y, T(0)) + std::max(y - hi[a], T(0));
            gap2 += gp * gp;
          }
          if (!(gap2 <= rad[c] * rad[c])) continue;
          if (lip > 0) {
            // exact pruning: the interpolated SDF is L-Lipschitz (L from the grid's node
            // differences; + 1 where the sphere may leave the grid box, for the distance
            // term), so no point of the cluster can be below thr if sdf(centre) - L r is not
            T y[3];
            T room = std::numeric_limits<T>::infinity();
            for (int a = 0; a < 3; ++a) {
              y[a] = apply_row(M, x, a);
              room = std::min(room, std::min(y[a] - g.lo[a], g.hi[a] - y[a]));
            }
            const T L = room >= rad[c] ? T(lip) : T(lip) + T(1);
            if (g(y) - L * rad[c] > thr + T(1e-12)) continue;
          }
          for (int64_t m = 0; m < cnt[c]; ++m) {
            const int64_t i = mem[c * P + m];
            const T* xp = X + 3 * i;
            T q[3];
            bool inside = true;
            for (int a = 0; a < 3; ++a) {
              q[a] = apply_row(M, xp, a);
              inside = inside && q[a] >= lo[a] && q[a] <= hi[a];
            }
            if (inside && g(q) < thr) acc += wt[i];
          }
        }
        o[s] = acc;
      }
    });
  });
  return out;
}

// The smallest SDF value over the points X (M, 3) placed by Mt and the lowest index attaining
// it. With clusters (C > 0) they are visited in the order of their lower bound sdf(centre) -
// L r and the search stops at the first bound above the best value found (`order`: C slots).
template <typename T>
void deepest_point(const Grid<T>& g, const T* Mt, const T* X, int64_t M, const T* cen,
                   const T* rad, const int64_t* mem, const int64_t* cnt, int64_t C, int64_t P,
                   T lip, std::vector<std::pair<T, int64_t>>& order, T& best, int64_t& bi) {
  best = std::numeric_limits<T>::infinity();
  bi = 0;
  auto visit = [&](int64_t i) {
    const T* xp = X + 3 * i;
    T q[3];
    for (int a = 0; a < 3; ++a) q[a] = apply_row(Mt, xp, a);
    const T d = g(q);
    if (d < best || (d == best && i < bi)) {
      best = d;
      bi = i;
    }
  };
  if (C == 0) {
    for (int64_t i = 0; i < M; ++i) visit(i);
    return;
  }
  for (int64_t c = 0; c < C; ++c) {
    const T* x = cen + 3 * c;
    T y[3];
    T room = std::numeric_limits<T>::infinity();
    for (int a = 0; a < 3; ++a) {
      y[a] = apply_row(Mt, x, a);
      room = std::min(room, std::min(y[a] - g.lo[a], g.hi[a] - y[a]));
    }
    const T L = room >= rad[c] ? lip : lip + T(1);
    order[c] = {g(y) - L * rad[c] - T(1e-12), c};
  }
  std::sort(order.begin(), order.end());
  for (int64_t k = 0; k < C; ++k) {
    if (order[k].first > best) break;
    const int64_t c = order[k].second;
    for (int64_t m = 0; m < cnt[c]; ++m) visit(mem[c * P + m]);
  }
}

// For every placement T (S, 4, 4): the smallest SDF value over the points (M, 3) it places in
// the object's frame, and the index of the point (ObjectModel.min_sdf). With clusters of the
// points (centres, radii, members, counts; C > 0), the clusters are visited in the order of
// their lower bound sdf(centre) - L r (L: the interpolant's Lipschitz constant, + 1 where the
// sphere may leave the grid box) and the search stops at the first bound above the best value
// found: the same minimum, exactly.
std::vector<torch::Tensor> min_sdf(torch::Tensor T_rel, torch::Tensor pts, torch::Tensor grid,
                                   torch::Tensor glo, torch::Tensor ghi, torch::Tensor gtop,
                                   std::vector<int64_t> strides, double inv_h,
                                   torch::Tensor centres, torch::Tensor radii,
                                   torch::Tensor members, torch::Tensor counts, double lip) {
  const auto ft = T_rel.scalar_type();
  need(T_rel, "T_rel", ft);
  need(pts, "pts", ft);
  need_rows(T_rel, "T_rel", T_rel.size(0), 16);
  need_rows(pts, "pts", pts.size(0), 3);
  TORCH_CHECK(pts.size(0) > 0, "scope_torch.fast: min_sdf needs at least one point");
  need_grid(grid, glo, ghi, gtop, strides, ft);
  need_clusters(centres, radii, members, counts, pts.size(0), ft);
  const int64_t S = T_rel.size(0), M = pts.size(0), C = centres.size(0);
  const int64_t P = C > 0 ? members.size(1) : 0;
  torch::Tensor val = torch::empty({S}, T_rel.options());
  torch::Tensor arg = torch::empty({S}, T_rel.options().dtype(torch::kLong));
  AT_DISPATCH_FLOATING_TYPES(T_rel.scalar_type(), "min_sdf", [&] {
    using T = scalar_t;
    const Grid<T> g = make_grid<T>(grid, glo, ghi, gtop, strides, inv_h);
    const T* Tr = T_rel.data_ptr<T>();
    const T* X = pts.data_ptr<T>();
    const T* cen = C > 0 ? centres.data_ptr<T>() : nullptr;
    const T* rad = C > 0 ? radii.data_ptr<T>() : nullptr;
    const int64_t* mem = C > 0 ? members.data_ptr<int64_t>() : nullptr;
    const int64_t* cnt = C > 0 ? counts.data_ptr<int64_t>() : nullptr;
    T* vo = val.data_ptr<T>();
    int64_t* ao = arg.data_ptr<int64_t>();
    at::parallel_for(0, S, 4, [&](int64_t s0, int64_t s1) {
      std::vector<std::pair<T, int64_t>> order(C);
      for (int64_t s = s0; s < s1; ++s) {
        T best;
        int64_t bi;
        deepest_point(g, Tr + 16 * s, X, M, cen, rad, mem, cnt, C, P, T(lip), order, best, bi);
        vo[s] = best;
        ao[s] = bi;
      }
    });
  });
  return {val, arg};
}


// Value and gradient of the trilinear SDF at p (ObjectModel._interpolate with its gradient):
// the same lerps, and outside the grid box the distance term and its gradient.
template <typename T>
T grid_value_grad(const Grid<T>& g, const T* p, T* grad) {
  T q[3], t[3], diff[3];
  int64_t base = 0;
  T out2 = 0;
  for (int a = 0; a < 3; ++a) {
    q[a] = std::min(std::max(p[a], g.lo[a]), g.hi[a]);
    const T u = (q[a] - g.lo[a]) * g.inv_h;
    const T i0 = std::min(std::max(std::floor(u), T(0)), g.top[a]);
    t[a] = u - i0;
    base += int64_t(i0) * g.strides[a];
    diff[a] = p[a] - q[a];
    out2 += diff[a] * diff[a];
  }
  T c[2][2][2];
  for (int a = 0; a < 2; ++a)
    for (int b = 0; b < 2; ++b)
      for (int k = 0; k < 2; ++k)
        c[a][b][k] = T(g.values[base + a * g.strides[0] + b * g.strides[1] + k * g.strides[2]]);
  T cz[2][2], cyz[2];
  for (int a = 0; a < 2; ++a)
    for (int b = 0; b < 2; ++b) cz[a][b] = lerp(c[a][b][0], c[a][b][1], t[2]);
  for (int a = 0; a < 2; ++a) cyz[a] = lerp(cz[a][0], cz[a][1], t[1]);
  T d = lerp(cyz[0], cyz[1], t[0]);
  T dz1[2], dyv[2];
  for (int a = 0; a < 2; ++a) {
    dz1[a] = lerp(c[a][0][1] - c[a][0][0], c[a][1][1] - c[a][1][0], t[1]);
    dyv[a] = cz[a][1] - cz[a][0];
  }
  grad[0] = (cyz[1] - cyz[0]) * g.inv_h;
  grad[1] = lerp(dyv[0], dyv[1], t[0]) * g.inv_h;
  grad[2] = lerp(dz1[0], dz1[1], t[0]) * g.inv_h;
  if (out2 > 0) {
    const T dist = std::sqrt(out2);
    d = d + dist;
    for (int a = 0; a < 3; ++a)
      if (diff[a] != 0) grad[a] = diff[a] / dist;
  }
  return d;
}

// geometry.rotation_from_z (Duff et al. 2017): row-major R whose third column is n / |n|.
template <typename T>
void rotation_from_z(const T* n_in, T* R) {
  const T norm = std::sqrt(n_in[0] * n_in[0] + n_in[1] * n_in[1] + n_in[2] * n_in[2]);
  const T nx = n_in[0] / norm, ny = n_in[1] / norm, nz = n_in[2] / norm;
  const T sign = nz >= 0 ? T(1) : T(-1);
  const T a = T(-1) / (sign + nz);
  const T b = nx * ny * a;
  R[0] = T(1) + sign * nx * nx * a;  R[1] = b;                    R[2] = nx;
  R[3] = sign * b;                   R[4] = sign + ny * ny * a;   R[5] = ny;
  R[6] = -sign * nx;                 R[7] = -ny;                  R[8] = nz;
}

// Row-major 3x3 product C = A B, A the rotation block of a row-major 4x4.
template <typename T>
void rot_mul(const T* A4, const T* B, T* C) {
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j)
      C[3 * i + j] = (A4[4 * i] * B[j] + A4[4 * i + 1] * B[3 + j]) + A4[4 * i + 2] * B[6 + j];
}

// The joint contact model (contact_model.JointContact) of S placements in one pass: for each,
// T_rel (poker -> tool frame), A_t (tool frame -> tool E), A_p (tool frame -> poker E), both
// arms' wrenches and diagonal weights. The poker's deepest point (min_sdf's search), its
// projection onto the tool's surface, the tangency of the normals, the two friction-cone fits
// (and with `both` the poker-normal explanation, the better one kept). Out (S, 6): L_J, gap,
// tangency, qp_tool, qp_poker, normal_from_poker (0/1).
torch::Tensor joint_contact_pairs(
    torch::Tensor T_rel, torch::Tensor A_t, torch::Tensor A_p, torch::Tensor w_t,
    torch::Tensor W_t, torch::Tensor w_p, torch::Tensor W_p, torch::Tensor pts, torch::Tensor nrm,
    torch::Tensor centres, torch::Tensor radii, torch::Tensor members, torch::Tensor counts,
    double lip, torch::Tensor grid, torch::Tensor glo, torch::Tensor ghi, torch::Tensor gtop,
    std::vector<int64_t> strides, double inv_h, torch::Tensor E, torch::Tensor cnrm,
    double gap_sigma, double inv_tan2, bool both) {
  const auto ft = T_rel.scalar_type();
  const int64_t S = T_rel.size(0), M = pts.size(0), C = centres.size(0);
  for (auto [t, nm] : {std::pair{T_rel, "T_rel"}, {A_t, "A_t"}, {A_p, "A_p"}})
    need(t, nm, ft), need_rows(t, nm, S, 16);
  for (auto [t, nm] : {std::pair{w_t, "w_t"}, {W_t, "W_t"}, {w_p, "w_p"}, {W_p, "W_p"}})
    need(t, nm, ft), need_rows(t, nm, S, 6);
  need(pts, "pts", ft);
  need(nrm, "nrm", ft);
  need_rows(pts, "pts", M, 3);
  need_rows(nrm, "nrm", M, 3);
  TORCH_CHECK(M > 0 && C > 0, "scope_torch.fast: joint_contact_pairs needs points and clusters");
  need_grid(grid, glo, ghi, gtop, strides, ft);
  need_clusters(centres, radii, members, counts, M, ft);
  need(E, "E", ft);
  need(cnrm, "cone normals", ft);
  TORCH_CHECK(E.dim() == 2 && E.size(1) >= 3 && E.size(1) <= 16, "scope_torch.fast: bad cone");
  const int64_t P = members.size(1);
  torch::Tensor out = torch::empty({S, 6}, T_rel.options());
  AT_DISPATCH_FLOATING_TYPES(ft, "joint_contact_pairs", [&] {
    using T = scalar_t;
    const Grid<T> g = make_grid<T>(grid, glo, ghi, gtop, strides, inv_h);
    const Cone<T> K{int(E.size(1)), E.data_ptr<T>(), cnrm.data_ptr<T>()};
    const T* Tr = T_rel.data_ptr<T>();
    const T* At = A_t.data_ptr<T>();
    const T* Ap = A_p.data_ptr<T>();
    const T *wt = w_t.data_ptr<T>(), *Wt = W_t.data_ptr<T>();
    const T *wp = w_p.data_ptr<T>(), *Wp = W_p.data_ptr<T>();
    const T* X = pts.data_ptr<T>();
    const T* N = nrm.data_ptr<T>();
    const T* cen = centres.data_ptr<T>();
    const T* rad = radii.data_ptr<T>();
    const int64_t* mem = members.data_ptr<int64_t>();
    const int64_t* cnt = counts.data_ptr<int64_t>();
    T* o = out.data_ptr<T>();
    const T gs = T(gap_sigma), it2 = T(inv_tan2);
    at::parallel_for(0, S, 4, [&](int64_t s0, int64_t s1) {
      std::vector<std::pair<T, int64_t>> order(C);
      for (int64_t s = s0; s < s1; ++s) {
        const T* Mt = Tr + 16 * s;
        // the deepest (or nearest) poker point: min_sdf's ordered cluster search
        T best;
        int64_t bi;
        deepest_point(g, Mt, X, M, cen, rad, mem, cnt, C, P, T(lip), order, best, bi);
        // its projection onto the tool's surface, the normals
        T q[3], gr[3], n[3], cp[3], np[3];
        for (int a = 0; a < 3; ++a) q[a] = apply_row(Mt, X + 3 * bi, a);
        const T d = grid_value_grad(g, q, gr);
        const T gn = std::max(std::sqrt(gr[0] * gr[0] + gr[1] * gr[1] + gr[2] * gr[2]), T(1e-12));
        for (int a = 0; a < 3; ++a) {
          n[a] = gr[a] / gn;
          cp[a] = q[a] - d * n[a];
          const T* v = N + 3 * bi;
          np[a] = (Mt[4 * a] * v[0] + Mt[4 * a + 1] * v[1]) + Mt[4 * a + 2] * v[2];
        }
        T tan = 0;
        for (int a = 0; a < 3; ++a) tan += (n[a] + np[a]) * (n[a] + np[a]);
        const T* At4 = At + 16 * s;
        const T* Ap4 = Ap + 16 * s;
        T rt[3], rp[3];
        for (int a = 0; a < 3; ++a) {
          rt[a] = apply_row(At4, cp, a);
          rp[a] = apply_row(Ap4, cp, a);
        }
        auto fits = [&](const T* nz, T& qt, T& qp) {
          T Rz[9], Rc[9], mz[3] = {-nz[0], -nz[1], -nz[2]}, f[3];
          rotation_from_z(nz, Rz);
          rot_mul(At4, Rz, Rc);
          qt = cone_fit(Rc, rt, wt + 6 * s, Wt + 6 * s, K, f);
          rotation_from_z(mz, Rz);
          rot_mul(Ap4, Rz, Rc);
          qp = cone_fit(Rc, rp, wp + 6 * s, Wp + 6 * s, K, f);
        };
        T qt, qp;
        fits(n, qt, qp);
        const T g2 = (best / gs) * (best / gs);
        T L = (qt + qp) + g2;
        L = L + tan * it2;
        T from_poker = 0;
        if (both) {
          const T pn = std::max(std::sqrt(np[0] * np[0] + np[1] * np[1] + np[2] * np[2]), T(1e-12));
          T n2[3] = {-np[0] / pn, -np[1] / pn, -np[2] / pn};
          T qt2, qp2;
          fits(n2, qt2, qp2);
          const T L2 = (qt2 + qp2) + g2;
          if (L2 < L) {
            L = L2, qt = qt2, qp = qp2, from_poker = 1;
          }
        }
        T* os = o + 6 * s;
        os[0] = L, os[1] = best, os[2] = tan, os[3] = qt, os[4] = qp, os[5] = from_poker;
      }
    });
  });
  return out;
}

}  // namespace

void register_ik_kernels(pybind11::module_& m);  // ik_kernels.cpp

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("cpf_filter", &cpf_filter, "every CPFGrasp step of every row, fused");
  m.def("cost_table", &cost_table, "QP cost of every region sample under every hypothesis");
  m.def("area_below", &area_below, "penetrated area per placement (clustered SDF queries)");
  m.def("min_sdf", &min_sdf, "smallest SDF value over placed points, per placement");
  m.def("joint_contact_pairs", &joint_contact_pairs, "the joint contact model per placement");
  m.def("cone_fit_frames", &cone_fit_frames, "friction-cone fit from contact frames");
  register_ik_kernels(m);
}
