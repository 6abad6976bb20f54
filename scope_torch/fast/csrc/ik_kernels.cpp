// Damped-least-squares inverse kinematics of a serial chain: every row's iterations in one call.
//
// The arithmetic mirrors scope_torch/robot/ik.py (_dls): forward kinematics and the geometric
// Jacobian in the base frame as pytorch-kinematics computes them (world_T[f] = world_T[parent]
// @ offset[f] @ joint(q); J_v = z x (p_ee - p_i), J_w = z for a revolute joint), the pose error
// [p_t - p; log(R_t R^T)] (the rotation vector through the quaternion, w >= 0), the step
// dq = J^T (J J^T + lambda^2 I)^-1 e with lambda^2 = damping + 0.01 |e|^2, scaled so that no
// joint moves more than max_step, clamped to the limits; a row stops once both error norms are
// below tol. Rows are independent: the result does not depend on the number of threads.
#include <torch/extension.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <vector>

namespace {

void need_ik(const torch::Tensor& t, const char* name, at::ScalarType dtype, int64_t numel) {
  TORCH_CHECK(t.device().is_cpu(), "scope_torch.fast: ", name, " must be a CPU tensor");
  TORCH_CHECK(t.is_contiguous(), "scope_torch.fast: ", name, " must be contiguous");
  TORCH_CHECK(t.scalar_type() == dtype, "scope_torch.fast: ", name, " must be ",
              c10::toString(dtype), ", got ", c10::toString(t.scalar_type()));
  TORCH_CHECK(numel < 0 || t.numel() == numel, "scope_torch.fast: ", name, " must hold ", numel,
              " values, got shape ", t.sizes());
}

constexpr int kMaxJoints = 16;

template <typename T>
struct Chain {
  int64_t F;             // frames, base first
  int64_t n;             // joints
  const T* off;          // (F, 16) row-major offset of each frame in its parent (serial)
  const T* axis;         // (F, 3) joint axis in the frame
  const int64_t* type;   // (F,) 0 fixed, 1 revolute, 2 prismatic
  const int64_t* qi;     // (F,) joint index of the frame (-1 when fixed)
};

// C = A @ B for row-major 4x4 homogeneous transforms
template <typename T>
inline void mul44(const T* A, const T* B, T* C) {
  for (int i = 0; i < 4; ++i)
    for (int j = 0; j < 4; ++j) {
      T s = 0;
      for (int k = 0; k < 4; ++k) s += A[4 * i + k] * B[4 * k + j];
      C[4 * i + j] = s;
    }
}

// The pose of the last frame (16) and, when J is given, the geometric Jacobian (6 x n, row major)
template <typename T>
void fk_jac(const Chain<T>& c, const T* q, T* Tee, T* J) {
  T W[16], L[16], tmp[16];
  T zs[kMaxJoints][3], ps[kMaxJoints][3];
  int64_t types[kMaxJoints];
  int nd = 0;
  for (int i = 0; i < 16; ++i) W[i] = (i % 5 == 0) ? T(1) : T(0);
  for (int64_t f = 0; f < c.F; ++f) {
    const T* O = c.off + 16 * f;
    const int64_t ty = c.type[f];
    if (ty == 0) {
      std::copy(O, O + 16, L);
    } else {
      // joint transform about / along the unit axis
      T Jt[16];
      for (int i = 0; i < 16; ++i) Jt[i] = (i % 5 == 0) ? T(1) : T(0);
      const T* a = c.axis + 3 * f;
      const T th = q[c.qi[f]];
      if (ty == 1) {
        const T s = std::sin(th), co = std::cos(th), v = T(1) - co;
        const T x = a[0], y = a[1], z = a[2];
        Jt[0] = x * x * v + co;
        Jt[1] = x * y * v - z * s;
        Jt[2] = x * z * v + y * s;
        Jt[4] = y * x * v + z * s;
        Jt[5] = y * y * v + co;
        Jt[6] = y * z * v - x * s;
        Jt[8] = z * x * v - y * s;
        Jt[9] = z * y * v + x * s;
        Jt[10] = z * z * v + co;
      } else {
        Jt[3] = a[0] * th;
        Jt[7] = a[1] * th;
        Jt[11] = a[2] * th;
      }
      mul44(O, Jt, L);
    }
    mul44(W, L, tmp);
    std::copy(tmp, tmp + 16, W);
    if (ty != 0 && J != nullptr) {
      const T* a = c.axis + 3 * f;
      for (int i = 0; i < 3; ++i) {
        zs[nd][i] = W[4 * i] * a[0] + W[4 * i + 1] * a[1] + W[4 * i + 2] * a[2];
        ps[nd][i] = W[4 * i + 3];
      }
      types[nd] = ty;
      ++nd;
    }
  }
  std::copy(W, W + 16, Tee);
  if (J == nullptr) return;
  const int64_t n = c.n;
  for (int k = 0; k < nd; ++k) {
    const T* z = zs[k];
    if (types[k] == 1) {
      const T d0 = W[3] - ps[k][0], d1 = W[7] - ps[k][1], d2 = W[11] - ps[k][2];
      J[0 * n + k] = z[1] * d2 - z[2] * d1;
      J[1 * n + k] = z[2] * d0 - z[0] * d2;
      J[2 * n + k] = z[0] * d1 - z[1] * d0;
      J[3 * n + k] = z[0];
      J[4 * n + k] = z[1];
      J[5 * n + k] = z[2];
    } else {
      J[0 * n + k] = z[0];
      J[1 * n + k] = z[1];
      J[2 * n + k] = z[2];
      J[3 * n + k] = J[4 * n + k] = J[5 * n + k] = 0;
    }
  }
}

// [p_t - p; log(R_t R^T)] (6)
template <typename T>
void pose_err(const T* Tt, const T* Tc, T* e) {
  for (int i = 0; i < 3; ++i) e[i] = Tt[4 * i + 3] - Tc[4 * i + 3];
  T R[3][3];  // R_t R_c^T
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) {
      T s = 0;
      for (int k = 0; k < 3; ++k) s += Tt[4 * i + k] * Tc[4 * j + k];
      R[i][j] = s;
    }
  // quaternion (w, x, y, z) from the best-conditioned candidate (Shepperd)
  const T m00 = R[0][0], m11 = R[1][1], m22 = R[2][2];
  // the candidate of the largest |component| (the first on ties, as pytorch-kinematics'
  // matrix_to_quaternion takes the argmax)
  const T a[4] = {T(1) + m00 + m11 + m22, T(1) + m00 - m11 - m22, T(1) - m00 + m11 - m22,
                  T(1) - m00 - m11 + m22};
  int best = 0;
  for (int k = 1; k < 4; ++k)
    if (a[k] > a[best]) best = k;
  T qw, qx, qy, qz;
  if (best == 0) {
    const T r = std::sqrt(std::max(T(0), a[0]));
    qw = T(0.5) * r;
    const T s = T(0.5) / std::max(r, T(0.1));
    qx = (R[2][1] - R[1][2]) * s;
    qy = (R[0][2] - R[2][0]) * s;
    qz = (R[1][0] - R[0][1]) * s;
  } else if (best == 1) {
    const T r = std::sqrt(std::max(T(0), a[1]));
    qx = T(0.5) * r;
    const T s = T(0.5) / std::max(r, T(0.1));
    qw = (R[2][1] - R[1][2]) * s;
    qy = (R[1][0] + R[0][1]) * s;
    qz = (R[0][2] + R[2][0]) * s;
  } else if (best == 2) {
    const T r = std::sqrt(std::max(T(0), a[2]));
    qy = T(0.5) * r;
    const T s = T(0.5) / std::max(r, T(0.1));
    qw = (R[0][2] - R[2][0]) * s;
    qx = (R[1][0] + R[0][1]) * s;
    qz = (R[2][1] + R[1][2]) * s;
  } else {
    const T r = std::sqrt(std::max(T(0), a[3]));
    qz = T(0.5) * r;
    const T s = T(0.5) / std::max(r, T(0.1));
    qw = (R[1][0] - R[0][1]) * s;
    qx = (R[0][2] + R[2][0]) * s;
    qy = (R[2][1] + R[1][2]) * s;
  }
  if (qw < 0) {
    qw = -qw;
    qx = -qx;
    qy = -qy;
    qz = -qz;
  }
  const T nv = std::sqrt(qx * qx + qy * qy + qz * qz);
  const T half = std::atan2(nv, qw);
  const T ang = 2 * half;
  // v = sin(half) u; the rotation vector is ang u = v * ang / sin(half)
  const T ratio = std::abs(ang) < T(1e-6) ? T(0.5) - ang * ang / T(48) : std::sin(half) / ang;
  e[3] = qx / ratio;
  e[4] = qy / ratio;
  e[5] = qz / ratio;
}

// Solve the 6x6 SPD system A x = b in place (Cholesky); returns false where it is not SPD
template <typename T>
bool chol6(T A[6][6], T* b) {
  for (int j = 0; j < 6; ++j) {
    T d = A[j][j];
    for (int k = 0; k < j; ++k) d -= A[j][k] * A[j][k];
    if (!(d > 0)) return false;
    d = std::sqrt(d);
    A[j][j] = d;
    for (int i = j + 1; i < 6; ++i) {
      T s = A[i][j];
      for (int k = 0; k < j; ++k) s -= A[i][k] * A[j][k];
      A[i][j] = s / d;
    }
  }
  for (int i = 0; i < 6; ++i) {
    T s = b[i];
    for (int k = 0; k < i; ++k) s -= A[i][k] * b[k];
    b[i] = s / A[i][i];
  }
  for (int i = 5; i >= 0; --i) {
    T s = b[i];
    for (int k = i + 1; k < 6; ++k) s -= A[k][i] * b[k];
    b[i] = s / A[i][i];
  }
  return true;
}

template <typename T>
Chain<T> make_chain(const torch::Tensor& off, const torch::Tensor& axis, const torch::Tensor& type,
                    const torch::Tensor& qi, int64_t n) {
  const int64_t F = type.numel();
  need_ik(off, "offsets", off.scalar_type(), F * 16);
  need_ik(axis, "axes", off.scalar_type(), F * 3);
  need_ik(type, "types", torch::kLong, F);
  need_ik(qi, "joint_index", torch::kLong, F);
  TORCH_CHECK(n >= 1 && n <= kMaxJoints, "scope_torch.fast: 1 to ", kMaxJoints, " joints, got ", n);
  const int64_t* ty = type.data_ptr<int64_t>();
  const int64_t* ji = qi.data_ptr<int64_t>();
  int64_t nd = 0;
  for (int64_t f = 0; f < F; ++f) {
    TORCH_CHECK(ty[f] >= 0 && ty[f] <= 2, "scope_torch.fast: joint types are 0, 1, 2");
    if (ty[f] != 0) {
      TORCH_CHECK(ji[f] == nd, "scope_torch.fast: joint_index must count the moving joints");
      ++nd;
    }
  }
  TORCH_CHECK(nd == n, "scope_torch.fast: the chain has ", nd, " moving joints, not ", n);
  return Chain<T>{F, n, off.data_ptr<T>(), axis.data_ptr<T>(), ty, ji};
}

// forward kinematics and Jacobian of rows q (B, n): (T (B, 4, 4), J (B, 6, n))
std::vector<torch::Tensor> serial_fk_jac(torch::Tensor q, torch::Tensor off, torch::Tensor axis,
                                         torch::Tensor type, torch::Tensor qi) {
  const auto ft = q.scalar_type();
  TORCH_CHECK(ft == torch::kDouble || ft == torch::kFloat, "scope_torch.fast: q must be float");
  TORCH_CHECK(q.dim() == 2, "scope_torch.fast: q must be (B, n)");
  const int64_t B = q.size(0), n = q.size(1);
  need_ik(q, "q", ft, B * n);
  need_ik(off, "offsets", ft, -1);
  torch::Tensor Tout = torch::empty({B, 4, 4}, q.options());
  torch::Tensor Jout = torch::empty({B, 6, n}, q.options());
  AT_DISPATCH_FLOATING_TYPES(ft, "serial_fk_jac", [&] {
    using T = scalar_t;
    const Chain<T> c = make_chain<T>(off, axis, type, qi, n);
    const T* qp = q.data_ptr<T>();
    T* To = Tout.data_ptr<T>();
    T* Jo = Jout.data_ptr<T>();
    at::parallel_for(0, B, 64, [&](int64_t b0, int64_t b1) {
      for (int64_t b = b0; b < b1; ++b) fk_jac(c, qp + n * b, To + 16 * b, Jo + 6 * n * b);
    });
  });
  return {Tout, Jout};
}

// Every row's DLS iterations from q0 (M, n) towards targets (M, 4, 4): (q, converged, error)
std::vector<torch::Tensor> dls_ik(torch::Tensor q0, torch::Tensor target, torch::Tensor lo,
                                  torch::Tensor hi, torch::Tensor off, torch::Tensor axis,
                                  torch::Tensor type, torch::Tensor qi, double tol,
                                  int64_t max_iter, double damping, double max_step) {
  const auto ft = q0.scalar_type();
  TORCH_CHECK(ft == torch::kDouble || ft == torch::kFloat, "scope_torch.fast: q0 must be float");
  TORCH_CHECK(q0.dim() == 2, "scope_torch.fast: q0 must be (M, n)");
  const int64_t M = q0.size(0), n = q0.size(1);
  need_ik(q0, "q0", ft, M * n);
  need_ik(target, "target", ft, M * 16);
  need_ik(lo, "lower", ft, n);
  need_ik(hi, "upper", ft, n);
  need_ik(off, "offsets", ft, -1);
  TORCH_CHECK(max_iter >= 0, "scope_torch.fast: max_iter must be >= 0");
  torch::Tensor q = q0.clone();
  torch::Tensor ok = torch::zeros({M}, q0.options().dtype(torch::kBool));
  torch::Tensor err = torch::empty({M}, q0.options());
  AT_DISPATCH_FLOATING_TYPES(ft, "dls_ik", [&] {
    using T = scalar_t;
    const Chain<T> c = make_chain<T>(off, axis, type, qi, n);
    const T* Tt = target.data_ptr<T>();
    const T* L = lo.data_ptr<T>();
    const T* H = hi.data_ptr<T>();
    T* qp = q.data_ptr<T>();
    bool* okp = ok.data_ptr<bool>();
    T* ep = err.data_ptr<T>();
    const T tl = T(tol), dmp = T(damping), mstep = T(max_step);
    at::parallel_for(0, M, 8, [&](int64_t r0, int64_t r1) {
      T Tc[16], J[6 * kMaxJoints], e[6], x[6], dq[kMaxJoints], A[6][6];
      for (int64_t r = r0; r < r1; ++r) {
        T* qr = qp + n * r;
        const T* Tr = Tt + 16 * r;
        for (int64_t it = 0; it < max_iter; ++it) {
          fk_jac(c, qr, Tc, J);
          pose_err(Tr, Tc, e);
          const T enp = std::sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2]);
          const T enr = std::sqrt(e[3] * e[3] + e[4] * e[4] + e[5] * e[5]);
          if (enp < tl && enr < tl) break;
          T e2 = 0;
          for (int i = 0; i < 6; ++i) e2 += e[i] * e[i];
          const T lam2 = dmp + T(0.01) * e2;
          for (int i = 0; i < 6; ++i)
            for (int j = 0; j < 6; ++j) {
              T s = 0;
              for (int64_t k = 0; k < n; ++k) s += J[i * n + k] * J[j * n + k];
              A[i][j] = s + (i == j ? lam2 : T(0));
            }
          std::copy(e, e + 6, x);
          if (!chol6(A, x)) break;  // not reached for lam2 > 0 and finite errors
          T amax = 0;
          for (int64_t k = 0; k < n; ++k) {
            T s = 0;
            for (int i = 0; i < 6; ++i) s += J[i * n + k] * x[i];
            dq[k] = s;
            amax = std::max(amax, std::abs(s));
          }
          const T scale = std::min(T(1), mstep / std::max(amax, T(1e-30)));
          for (int64_t k = 0; k < n; ++k) qr[k] = std::min(std::max(qr[k] + scale * dq[k], L[k]), H[k]);
        }
        fk_jac<T>(c, qr, Tc, nullptr);
        pose_err(Tr, Tc, e);
        const T enp = std::sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2]);
        const T enr = std::sqrt(e[3] * e[3] + e[4] * e[4] + e[5] * e[5]);
        okp[r] = (enp < tl) && (enr < tl);
        ep[r] = enp + enr;
      }
    });
  });
  return {q, ok, err};
}

}  // namespace

void register_ik_kernels(pybind11::module_& m) {
  m.def("serial_fk_jac", &serial_fk_jac, "serial-chain pose and geometric Jacobian per row");
  m.def("dls_ik", &dls_ik, "damped-least-squares IK iterations of every row");
}
