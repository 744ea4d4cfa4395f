// 3D RANSAC voting kernel for rgbd_pose: hypothesis generation, voting and inlier
// counting. Plain CUDA C with an extern "C" API and no PyTorch headers, so the
// shared library does not depend on PyTorch's C++ ABI and keeps working across
// PyTorch releases (docs/geometry.md). Called through ctypes with device pointers
// and the caller's CUDA stream.
//
// Semantics match voting_cuda/ransac.py (up to float64 rounding at the inlier cone's
// boundary: torch evaluates the test as a matrix product): centred float64 coordinates,
// unit directions, pairs drawn by the caller, exact common-perpendicular midpoint,
// inlier iff ((h - p).v) |(h - p).v| >= theta^2 |h - p|^2.

#include <cuda_runtime.h>
#include <math.h>

#define RGBD_VOTE_TILE 128
#define RGBD_VOTE_ABI 1
#define RGBD_PARALLEL_SIN2 1e-6  // keep equal to PARALLEL_SIN2 in ransac.py

// Midpoint of the common perpendicular of p1 + s v1 and p2 + t v2 (unit v1, v2).
// Exact at any angle; returns false for near-parallel pairs or non-finite results.
__host__ __device__ static inline bool rgbd_hypothesis(const double* p1, const double* v1, const double* p2,
                                                       const double* v2, double* h) {
    const double w0[3] = {p1[0] - p2[0], p1[1] - p2[1], p1[2] - p2[2]};
    const double b = v1[0] * v2[0] + v1[1] * v2[1] + v1[2] * v2[2];
    const double d = v1[0] * w0[0] + v1[1] * w0[1] + v1[2] * w0[2];
    const double e = v2[0] * w0[0] + v2[1] * w0[1] + v2[2] * w0[2];
    const double denom = 1.0 - b * b;
    if (!(denom >= RGBD_PARALLEL_SIN2)) return false;
    const double s = (b * e - d) / denom;
    const double t = (e - b * d) / denom;
    bool finite = true;
    for (int c = 0; c < 3; ++c) {
        h[c] = 0.5 * ((p1[c] + s * v1[c]) + (p2[c] + t * v2[c]));
        finite = finite && isfinite(h[c]);
    }
    return finite;
}

__host__ __device__ static inline bool rgbd_is_inlier(const double* h, const double* p, const double* v, double th2) {
    const double d0 = h[0] - p[0], d1 = h[1] - p[1], d2 = h[2] - p[2];
    const double dot = d0 * v[0] + d1 * v[1] + d2 * v[2];
    return dot * fabs(dot) >= th2 * (d0 * d0 + d1 * d1 + d2 * d2);
}

// One thread per hypothesis; the block's threads share tiles of the instance's points.
__global__ void rgbd_vote_kernel(const double* __restrict__ pts, const double* __restrict__ dirs,
                                 const unsigned char* __restrict__ valid, const long long* __restrict__ pairs,
                                 const unsigned char* __restrict__ pair_ok, int N, int K, double th2,
                                 long long* __restrict__ counts) {
    __shared__ double sp[RGBD_VOTE_TILE * 3];
    __shared__ double sv[RGBD_VOTE_TILE * 3];
    __shared__ unsigned char sm[RGBD_VOTE_TILE];
    const int b = blockIdx.y;
    const int k = blockIdx.x * blockDim.x + threadIdx.x;
    const double* P = pts + (size_t)b * N * 3;
    const double* V = dirs + (size_t)b * N * 3;
    const unsigned char* M = valid + (size_t)b * N;

    double h[3] = {0.0, 0.0, 0.0};
    bool ok = false;
    if (k < K && pair_ok[b]) {
        const long long i = pairs[((size_t)b * K + k) * 2];
        const long long j = pairs[((size_t)b * K + k) * 2 + 1];
        ok = rgbd_hypothesis(P + 3 * i, V + 3 * i, P + 3 * j, V + 3 * j, h);
    }
    long long cnt = 0;
    for (int base = 0; base < N; base += RGBD_VOTE_TILE) {
        const int i = base + threadIdx.x;
        if (i < N) {
            for (int c = 0; c < 3; ++c) {
                sp[3 * threadIdx.x + c] = P[3 * i + c];
                sv[3 * threadIdx.x + c] = V[3 * i + c];
            }
            sm[threadIdx.x] = M[i];
        }
        __syncthreads();
        if (ok) {
            const int lim = min(RGBD_VOTE_TILE, N - base);
            for (int j = 0; j < lim; ++j) cnt += (sm[j] && rgbd_is_inlier(h, sp + 3 * j, sv + 3 * j, th2)) ? 1 : 0;
        }
        __syncthreads();
    }
    if (k < K) counts[(size_t)b * K + k] = ok ? cnt : -1;
}

extern "C" {

int rgbd_vote_abi_version(void) { return RGBD_VOTE_ABI; }

// counts[b, k] for B instances x K hypotheses; every pointer is device memory. Returns a cudaError_t.
int rgbd_vote_count(const double* pts, const double* dirs, const unsigned char* valid, const long long* pairs,
                    const unsigned char* pair_ok, int B, int N, int K, double theta, long long* counts,
                    void* stream) {
    if (B <= 0 || K <= 0) return (int)cudaSuccess;
    dim3 grid((K + RGBD_VOTE_TILE - 1) / RGBD_VOTE_TILE, B);
    rgbd_vote_kernel<<<grid, RGBD_VOTE_TILE, 0, (cudaStream_t)stream>>>(pts, dirs, valid, pairs, pair_ok, N, K,
                                                                         theta * theta, counts);
    return (int)cudaGetLastError();
}

// The same arithmetic on the host, for checking the kernel's math on machines without a GPU.
void rgbd_vote_count_host(const double* pts, const double* dirs, const unsigned char* valid, const long long* pairs,
                          const unsigned char* pair_ok, int B, int N, int K, double theta, long long* counts) {
    const double th2 = theta * theta;
    for (int b = 0; b < B; ++b) {
        const double* P = pts + (size_t)b * N * 3;
        const double* V = dirs + (size_t)b * N * 3;
        for (int k = 0; k < K; ++k) {
            double h[3];
            const long long i = pairs[((size_t)b * K + k) * 2];
            const long long j = pairs[((size_t)b * K + k) * 2 + 1];
            if (!pair_ok[b] || !rgbd_hypothesis(P + 3 * i, V + 3 * i, P + 3 * j, V + 3 * j, h)) {
                counts[(size_t)b * K + k] = -1;
                continue;
            }
            long long cnt = 0;
            for (int n = 0; n < N; ++n)
                cnt += (valid[(size_t)b * N + n] && rgbd_is_inlier(h, P + 3 * n, V + 3 * n, th2)) ? 1 : 0;
            counts[(size_t)b * K + k] = cnt;
        }
    }
}

int rgbd_vote_device_count(int* n) { return (int)cudaGetDeviceCount(n); }

const char* rgbd_vote_error_string(int code) { return cudaGetErrorString((cudaError_t)code); }

}  // extern "C"
