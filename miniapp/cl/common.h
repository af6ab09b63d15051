/* Shared by every phase: sampling, the transfer function, opacity, ray
 * clipping and sample ownership.  The numbers they produce are defined in
 * MODEL.md; the comments cite its sections.
 *
 * Arithmetic choices (docs/numerics.md):
 *  - opacity enters as an optical depth tau = -(ds/unit) * log1p(-a), exact at
 *    a = 0 (tau = 0) and a = 1 (tau = inf), accurate for tiny a and for any
 *    ds/unit; the corrected opacity is a' = -expm1(-tau)  (MODEL.md 2);
 *  - transmittance along a ray is exp(-sum tau), the sum compensated (Kahan),
 *    so 10^4 samples of a = 1e-6 and a few of a = 0.999999 both stay right in
 *    float32; it is never negative, above one or NaN  (MODEL.md 4);
 *  - NaN data are transparent: a trilinear sample that gives a NaN vertex
 *    non-zero weight has opacity 0; +-Inf map to u = 1 / 0  (MODEL.md 5).
 */
#ifndef MINIAPP_COMMON_H
#define MINIAPP_COMMON_H

/* Built-in functions inlined.  The PoCL of the pip wheel (3.0) calls its
 * built-in library functions, fmin, floor, mad, select and the rest, as
 * out-of-line functions, and does not inline the header's own `inline`
 * functions either: a call per operation in every sample loop (seen in the
 * kernels' object code).  Where clang's element-wise builtins exist they
 * are used instead, each a single instruction, and `inline` is always
 * inlined: the same results (fmin and fmax keep IEEE minNum's rule, NaN
 * gives the other operand; only the sign of a zero result of fmin(-0, +0)
 * may differ), 1.5-1.8x the render rate on PoCL (docs/performance.md 2).
 * A compiler without them (a GPU vendor's) keeps its own, which it inlines.
 * Built with LIBRARY_BUILTINS=1, the library's are kept (for comparison).
 * The macros' operands are named so that no argument can be a member name
 * (.x) that a replacement list uses. */
#if defined(__has_builtin) && !defined(LIBRARY_BUILTINS)
#if __has_builtin(__builtin_elementwise_min) && __has_builtin(__builtin_elementwise_floor) \
    && __has_builtin(__builtin_elementwise_ceil) && __has_builtin(__builtin_elementwise_abs)
#undef fmin
#undef fmax
#undef min
#undef max
#undef clamp
#undef floor
#undef ceil
#undef fabs
#undef mad
#undef select
#undef isnan
#undef isinf
#undef inline                    /* PoCL defines it (to nothing) */
/* A second operand of another type (a scalar bound for a vector) is
 * converted to the first's type, as the OpenCL overloads do. */
#define fmin(A_, B_) __builtin_elementwise_min((A_), (__typeof__(A_))(B_))
#define fmax(A_, B_) __builtin_elementwise_max((A_), (__typeof__(A_))(B_))
#define min(A_, B_) __builtin_elementwise_min((A_), (__typeof__(A_))(B_))
#define max(A_, B_) __builtin_elementwise_max((A_), (__typeof__(A_))(B_))
#define clamp(X_, L_, H_) min(max((X_), (L_)), (H_))
#define floor(X_) __builtin_elementwise_floor(X_)
#define ceil(X_) __builtin_elementwise_ceil(X_)
#define fabs(X_) __builtin_elementwise_abs(X_)
/* mad as the expression it stands for; a * b + c contracts to one fma
 * where the device has it (OpenCL C's default FP_CONTRACT on).  The grid
 * vertices' positions are grid_coord's (below), never fused; sampled
 * values interpolate with LERP. */
#define mad(A_, B_, C_) ((A_) * (B_) + (C_))
/* The vector ?: is select (by each component's most significant bit). */
#define select(A_, B_, C_) ((C_) ? (B_) : (A_))
#define isnan(X_) ((X_) != (X_))
#define isinf(X_) (fabs(X_) == INFINITY)
#define inline inline __attribute__((always_inline))
#endif
#endif

/* exp, expm1 and log1p on a CPU target.  PoCL's are out-of-line library
 * calls, about 15 ns each here: with three per visible sample they were
 * half of the exact path's render time (docs/performance.md 2).  These are
 * the classic single-precision forms (Cody-Waite reduction by ln 2 in two
 * parts and Cephes' minimax polynomials for exp; log from the exponent and
 * a polynomial in the mantissa, log1p by the same polynomial in x where 1 +
 * x is near 1, else log(1 + x) corrected for its rounding), inlined; within 2 ulp of the float64 values over the whole float
 * range, with IEEE results at 0, -0, +-inf and NaN (tests/test_numerics.py
 * holds them to float64 numpy on a sweep and the edge cases).  A GPU keeps
 * its own (fast, in hardware); LIBRARY_MATH=1 keeps the library's. */
#if (defined(__x86_64__) || defined(__aarch64__) || defined(__i386__)) && !defined(LIBRARY_MATH)
#define OWN_MATH 1
/* 2^n for an integer n in [-252, 254] as two normal factors' product. */
inline float exp2i_mul(float e, int n)
{
    int n1 = n >> 1, n2 = n - n1;                /* each in [-126, 127] */
    return e * as_float((n1 + 127) << 23) * as_float((n2 + 127) << 23);
}

/* e^r - 1 for |r| <= ln2 / 2 (Cephes expf's polynomial). */
inline float expm1_reduced(float r)
{
    float p = 1.9875691500e-4f;
    p = p * r + 1.3981999507e-3f;
    p = p * r + 8.3334519073e-3f;
    p = p * r + 4.1665795894e-2f;
    p = p * r + 1.6666665459e-1f;
    p = p * r + 5.0000001201e-1f;
    return (p * r) * r + r;
}

/* x = n ln2 + r, |r| <= ln2 / 2 (ln2 in two parts: n r stays exact). */
inline float exp_reduce(float x, float *r)
{
    float n = __builtin_rintf(x * 1.44269504088896341f);
    *r = (x - n * 0.693359375f) - n * -2.12194440e-4f;
    return n;
}

/* m_exp and m_expm1 without their cases above 0 (NaN, overflow, and
 * m_expm1's e^x above 2^24 through m_exp): the same operations and values
 * for x <= 0 or -inf, where the kernels call them (a ray's transmittance
 * exp(-tau), a sample's opacity -expm1(-tau_k), tau >= 0), since a
 * vectorised loop evaluates every case each sample, m_expm1's through
 * m_exp a second polynomial (render_lanes' exact path 1.04-1.06x,
 * docs/performance.md 2). */
inline float m_exp_neg(float x)
{
    if (x < -103.972084f) return 0.0f;
    float r, n = exp_reduce(x, &r);
    return exp2i_mul(expm1_reduced(r) + 1.0f, (int)n);
}

inline float m_expm1_neg(float x)
{
    if (x == 0.0f) return x;                     /* +-0 */
    if (x < -17.3286800f) return -1.0f;          /* e^x < 2^-25: -1 to the float */
    float r, n = exp_reduce(x, &r);
    float q = expm1_reduced(r);
    if (n == 0.0f) return q;
    float t = exp2i_mul(1.0f, (int)n);           /* 2^n, exact */
    return t * q + (t - 1.0f);                   /* 2^n (e^r - 1) + (2^n - 1) */
}

inline float m_exp(float x)
{
    if (!(x == x)) return x;                     /* NaN */
    if (x > 88.7228390f) return INFINITY;
    return m_exp_neg(x);
}

inline float m_expm1(float x)
{
    if (!(x == x)) return x;                     /* NaN */
    if (x > 16.6355324f) return m_exp(x);        /* e^x >= 2^24: the 1 is below an ulp */
    return m_expm1_neg(x);
}

/* log(1 + f) + e ln2 for f = m - 1, m in [sqrt(1/2), sqrt(2)) (Cephes logf's
 * polynomial). */
inline float log_core(float f, float fe)
{
    float z = f * f;
    float y = 7.0376836292e-2f;
    y = y * f - 1.1514610310e-1f;
    y = y * f + 1.1676998740e-1f;
    y = y * f - 1.2420140846e-1f;
    y = y * f + 1.4249322787e-1f;
    y = y * f - 1.6668057665e-1f;
    y = y * f + 2.0000714765e-1f;
    y = y * f - 2.4999993993e-1f;
    y = y * f + 3.3333331174e-1f;
    y = y * f * z;
    y += fe * -2.12194440e-4f;
    y += -0.5f * z;
    return (f + y) + fe * 0.693359375f;
}

/* log u for u > 0 finite (Cephes logf): u = m 2^e. */
inline float m_log_pos(float u)
{
    uint b = as_uint(u);
    int e = (int)((b >> 23) & 0xff) - 126;       /* m in [0.5, 1) */
    float m = as_float((b & 0x007fffffu) | 0x3f000000u);
    if (m < 0.707106781186547524f) { e -= 1; m = m + m - 1.0f; } else { m = m - 1.0f; }
    return log_core(m, (float)e);
}

inline float m_log1p(float x)
{
    if (!(x == x) || x == 0.0f || x == INFINITY) return x;   /* NaN, +-0, inf */
    if (x < -1.0f) return NAN;
    if (x == -1.0f) return -INFINITY;
    float u = 1.0f + x;
    if (u > 0.707106781186547524f && u < 1.41421356237309505f)
        return log_core(x, 0.0f);                /* 1 + x unrounded: f = x itself */
    /* log u, and the rounding of 1 + x to first order: (x - (u - 1)) / u. */
    return m_log_pos(u) + (x - (u - 1.0f)) / u;
}
#undef exp
#undef expm1
#undef log1p
#define exp(X_) m_exp(X_)
#define expm1(X_) m_expm1(X_)
#define log1p(X_) m_log1p(X_)
#define exp_neg(X_) m_exp_neg(X_)
#define expm1_neg(X_) m_expm1_neg(X_)
#else
#define exp_neg(X_) exp(X_)
#define expm1_neg(X_) expm1(X_)
#endif

/* x^n for an integer 0 <= n < 256 by repeated squaring, n's bits from the
 * lowest: MODEL.md 5's specular power where the shininess is an integer of
 * at most 128 (kernels.phong_defines, render.cl specular_power).  A loop of
 * fixed length, so that with n a build constant (there) it unrolls into
 * floor(log2 n) squarings and popcount(n) - 1 multiplies, five for 20, and
 * the loop around it still vectorises (a loop while n > 0 has no trip count
 * the compiler can see: phong 1.6x slower).  Relative error at most (n - 1) u
 * (each squaring doubles the error before it), below float exp(n log x)'s
 * for n <= 100 (docs/numerics.md 6); 0^0 = 1, 0^n = 0, NaN^n NaN for n > 0
 * and 1 for n = 0 (as pow). */
inline float pown_squaring(float x, int n)
{
    float r = 1.0f, b = x;
#pragma unroll
    for (int i = 0; i < 8; ++i) {
        r = (n >> i) & 1 ? r * b : r;
        b = b * b;
    }
    return r;
}

/* Eight consecutive floats from a float-aligned address: an unaligned
 * vector load with clang (vload8 may be a call), else vload8. */
#if defined(__clang__)
typedef float float8_unaligned __attribute__((ext_vector_type(8), aligned(4)));
#define LOAD8(P_) (*(__global const float8_unaligned *)(P_))
#else
#define LOAD8(P_) vload8(0, (P_))
#endif

/* a + (b - a) t for sampled values (trilinear weights, table entries), an
 * expression the compiler inlines, where mix may be a call. */
#define LERP(A_, B_, T_) ((A_) + ((B_) - (A_)) * (T_))

/* Early ray termination: stop once the optical depth passes ERT_TAU
 * (transmittance below exp(-ERT_TAU)); what is left changes a colour by less
 * than that.  The default, 13.8155, is a transmittance of 1e-6. */
#ifndef ERT_TAU
#define ERT_TAU 13.8155106f
#endif

/* The part of the volume one rank holds, and the part it owns. */
typedef struct {
    int4 dim;        /* vertices held (x, y, z), ghosts included          */
    int4 off;        /* global index of the first vertex held             */
    int4 own_lo;     /* first owned vertex (global index)                 */
    int4 own_hi;     /* last owned vertex (global index)                  */
    int4 closed;     /* 1 where own_hi is a global bound (kept inclusive) */
    float4 origin;   /* world position of global vertex 0                 */
    float4 inv_spacing;
} volume_t;

/* The transfer function (MODEL.md 2): n points of (u, r, g, b, a). */
typedef struct {
    float smin;
    float inv_srange;   /* 1 / srange, rounded to float32 */
    int n;              /* points, or TF_TABLE's entries */
    float table_clear;  /* TF_TABLE: a lookup at x = u (n - 1) below it reads two
                           entries of opacity 0 (kernels.table_clear; -1: none) */
    float srange;       /* smax - smin (0: u = 0 everywhere) */
} tf_t;

/* u = clamp((s - smin) / (smax - smin), 0, 1) (MODEL.md 2), rounded as the
 * division is (docs/numerics.md 1).  A product by the rounded reciprocal put
 * u an ulp below a transfer-function point, so on the earlier side of a
 * jump, for 27 % of the integer labels s of [0, N], N <= 1000 (a label field
 * on its jump rendered nothing).  On a CPU (TF_U_DIVIDE, device.py) the
 * division itself, correctly rounded there (with PoCL the next form's fma
 * are calls: none's render 1.75x slower); elsewhere the product and one
 * correction by its remainder (Markstein's; fma is exact, and a GPU's
 * default division need not be correctly rounded): no quotient of 38.5 M
 * (those labels and random pairs) differs from the division.  s - smin is
 * clamped to [0, srange] first, so u is in [0, 1] (+-Inf: 1 and 0); the
 * callers test NaN themselves. */
#ifdef TF_U_DIVIDE
#define TF_U(T_, X_, S_) { \
    __typeof__(X_) x_ = clamp((S_) - (T_)->smin, 0.0f, (T_)->srange); \
    (X_) = (T_)->srange > 0.0f ? x_ / (T_)->srange : (__typeof__(X_))(0.0f); }
#else
#define TF_U(T_, X_, S_) { \
    __typeof__(X_) x_ = clamp((S_) - (T_)->smin, 0.0f, (T_)->srange); \
    __typeof__(X_) q_ = x_ * (T_)->inv_srange; \
    (X_) = fma(fma(-q_, (__typeof__(X_))((T_)->srange), x_), (__typeof__(X_))((T_)->inv_srange), q_); }
#endif
inline float tf_u(const tf_t *tf, float s)
{
    float u;
    TF_U(tf, u, s);
    return u;
}

/* The kernels' other arguments, each a struct filled once on the host
 * (miniapp/kernels.py packs them with the same layout: every member is a
 * 4-vector or one of four scalars, so no compiler pads them differently). */

/* The view (MODEL.md 3) and the part of the screen this launch renders. */
typedef struct {
    float4 eye, forward, right, up;   /* camera frame: up is the true up   */
    float tan_x, tan_y;               /* tan(fov/2) * aspect, tan(fov/2)   */
    int width, height;                /* the whole image                   */
    int4 rect;                        /* x, y, w, h of the partial image   */
    float step;                       /* render.step, world units          */
    float r_view;                     /* step / unit_distance (MODEL.md 2) */
    float ambient;
    float pad;
} camera_t;

/* One light (MODEL.md 4): a point light at `position`, or a directional
 * light travelling along the unit `direction`, whose rays start on the plane
 * through `position` = the corner of the volume bounds it meets first. */
typedef struct {
    float4 position;                  /* point: the light; directional: the first corner */
    float4 direction;                 /* directional: unit d                */
    float step;                       /* light.step, world units           */
    float r;                          /* step / unit_distance              */
    float intensity;                  /* MODEL.md 4: S = sum intensity_l T_l */
    int directional;
} light_t;

/* The light ray to x (MODEL.md 4): origin o, unit direction d, length dist;
 * 0 where it has no length (x is the point light, or not past a directional
 * light's start plane): then T = 1. */
inline int light_ray(const light_t *l, float3 x, float3 *o, float3 *d, float *dist)
{
    if (l->directional) {
        float3 dir = l->direction.xyz;
        float D = dot(x - l->position.xyz, dir);
        if (!(D > 0.0f)) return 0;
        *o = x - D * dir;
        /* Along an axis the start plane is the volume's face through the
         * first corner, and every ray's s_0 lies on it: put it there exactly
         * (x - D dir rounds it off the face by an ulp for some x, and the
         * sample of the face was dropped; kernels.start_corner puts the plane
         * on the face in index space too: docs/numerics.md 5). */
        if (dir.y == 0.0f && dir.z == 0.0f) o->x = l->position.x;
        if (dir.x == 0.0f && dir.z == 0.0f) o->y = l->position.y;
        if (dir.x == 0.0f && dir.y == 0.0f) o->z = l->position.z;
        *d = dir;
        *dist = D;
        return 1;
    }
    float3 dvec = x - l->position.xyz;
    float len = length(dvec);
    if (!(len > 0.0f)) return 0;
    *o = l->position.xyz;
    *d = dvec / len;
    *dist = len;
    return 1;
}

/* A shadow grid of res vertices spanning the domain [lo, hi] (MODEL.md 6). */
typedef struct {
    int4 res;
    float4 lo, hi;
} grid_t;

/* Blinn-Phong coefficients (MODEL.md 5), and the spacing the gradient's
 * differences divide by (numpy.gradient's). */
typedef struct {
    float diffuse, specular, shininess, pad;
    float4 spacing;
} phong_t;

/* Sample k of a ray from o along the unit direction d, at t = k * step: the
 * view samples (MODEL.md 3) and the light samples (MODEL.md 4) alike, so that
 * every rank and every probe forms the same float position. */
inline float3 ray_point(float3 o, float3 d, int k, float step)
{
    return o + ((float)k * step) * d;
}

/* A correctly rounded square root that the compiler inlines and
 * vectorises on a CPU (llvm.sqrt; PoCL's sqrt is an out-of-line call); the
 * device's own elsewhere. */
#ifdef OWN_MATH
#define SQRT3(X_) __builtin_sqrtf(X_)
#else
#define SQRT3(X_) sqrt(X_)
#endif

/* MODEL.md 3: the unit direction of the ray of pixel (i, j), from cam->eye:
 * p times the reciprocal of its length, the squares summed unfused, x and
 * y first (each its own statement, so never contracted).  That is PoCL's
 * normalize(p) to the bit (measured on 2^20 directions), written out so
 * that render_lanes' pixel_ray_lanes makes the same bits on any compiler.
 * |p|^2 >= 1 (forward is a unit vector orthogonal to right and up), so
 * normalize's rescaling of tiny or huge vectors never applies. */
inline float3 pixel_ray(const camera_t *cam, int i, int j)
{
    float xn = (2.0f * ((float)i + 0.5f) / (float)cam->width - 1.0f) * cam->tan_x;
    float yn = (1.0f - 2.0f * ((float)j + 0.5f) / (float)cam->height) * cam->tan_y;
    float3 p = cam->forward.xyz + xn * cam->right.xyz + yn * cam->up.xyz;
    float xx = p.x * p.x, yy = p.y * p.y, zz = p.z * p.z;
    float l2 = xx + yy;
    l2 = l2 + zz;
    return p * (1.0f / SQRT3(l2));
}

/* Coordinate of grid index n on an axis of res vertices over [lo, hi]: lo
 * + (hi - lo) (n / (res - 1)), rounded twice and never fused (OpenCL's mix
 * as PoCL computes it: the bits it gave, measured on 2^20 values), exactly
 * hi at the last index.  Every kernel forms a vertex coordinate here
 * (shadow_vertex, the sweep's planes, cl/shadow_sweep.cl sweep_setup_fast's
 * lanes), so they agree to the bit on any device: the vertices neighbouring
 * domains share on their faces and the light rays lying in block planes
 * depend on it (tests/test_lights_mpi.py).  Without a branch, so that a
 * loop over lanes vectorises. */
inline float grid_coord(float lo, float hi, int n, int res)
{
#pragma OPENCL FP_CONTRACT OFF
    float d = (hi - lo) * ((float)n / (float)(res - 1));
    float c = lo + d;
    return n == res - 1 ? hi : c;
}

/* World position of shadow-grid vertex (i, j, k): exact at both ends of each
 * axis, so that neighbouring domains' face vertices coincide. */
inline float3 shadow_vertex(const grid_t *g, int i, int j, int k)
{
    return (float3)(grid_coord(g->lo.x, g->hi.x, i, g->res.x),
                    grid_coord(g->lo.y, g->hi.y, j, g->res.y),
                    grid_coord(g->lo.z, g->hi.z, k, g->res.z));
}

inline float3 world_to_index(const volume_t *v, float3 p)
{
    return (p - v->origin.xyz) * v->inv_spacing.xyz;
}

/* Sample ownership (MODEL.md 3: a block owns the samples with t_in <= t_k <
 * t_out along the ray), decided per axis in global index space: inside the
 * slab, owned; on a face, owned where the ray enters the block there (lower
 * face with d > 0, upper face with d < 0); a ray lying in a block plane
 * (d == 0, either sign of zero) gives its samples to the block whose lower
 * face that is; on the volume's own bounds a sample is always inside.  Every
 * rank evaluates the same float position and direction, so a sample has
 * exactly one owner, and the light's own sample s_0 on a block face, edge or
 * corner goes to the block that the light ray enters. */
inline int owns_axis(float g, int lo, int hi, int lo_bound, int hi_bound, float d)
{
    float l = (float)lo, h = (float)hi;
    if (g > l && g < h) return 1;
    if (g == l) return lo_bound || d >= 0.0f;
    if (g == h) return hi_bound || d < 0.0f;
    return 0;
}

inline int owns(const volume_t *v, float3 g, float3 d)
{
    return owns_axis(g.x, v->own_lo.x, v->own_hi.x, v->own_lo.x == 0, v->closed.x, d.x)
         & owns_axis(g.y, v->own_lo.y, v->own_hi.y, v->own_lo.y == 0, v->closed.y, d.y)
         & owns_axis(g.z, v->own_lo.z, v->own_hi.z, v->own_lo.z == 0, v->closed.z, d.z);
}

/* The owned samples among k0 .. k1 of the ray o + (k step) d: one run
 * *ka .. *kb, found by testing `owns` inward from each end (the few samples
 * of a clip's slack); 0 if there are none.  They form one run because each
 * axis' owned set is an interval of the index g, and g moves monotonically
 * with k along a ray, float rounding included (k step, the fma or the sum
 * and the scale all round monotonically).  So a loop over ka .. kb takes
 * exactly the samples a test per sample would, without the test. */
inline int owned_run(const volume_t *v, float3 o, float3 d, float step, int k0, int k1,
                     int *ka, int *kb)
{
    int a = k0, b = k1;
    while (a <= b && !owns(v, world_to_index(v, ray_point(o, d, a, step)), d)) ++a;
    while (b > a && !owns(v, world_to_index(v, ray_point(o, d, b, step)), d)) --b;
    *ka = a;
    *kb = b;
    return a <= b;
}

/* Trilinear value at global index g (MODEL.md 1), NaN if a NaN vertex has
 * non-zero weight (MODEL.md 5).  Zero weights are skipped, so 0 * NaN and
 * 0 * Inf never enter the sum. */
/* The cell of the held vertices that holds global index g: the flat index of
 * its first vertex, the strides, the fractions f in [0, 1], and its first
 * vertex's held index per axis. */
typedef struct {
    size_t base, sy, sz;
    float3 f;
    int ix, iy, iz;
} cell_t;

inline cell_t cell_at(const volume_t *v, float3 g)
{
    float3 l = g - convert_float3(v->off.xyz);
    int3 i0 = clamp(convert_int3(floor(l)), (int3)(0), max(v->dim.xyz - 2, (int3)(0)));
    cell_t c;
    c.f = clamp(l - convert_float3(i0), 0.0f, 1.0f);
    c.sy = (size_t)v->dim.x;
    c.sz = (size_t)v->dim.x * (size_t)v->dim.y;
    c.base = (size_t)i0.x + c.sy * (size_t)i0.y + c.sz * (size_t)i0.z;
    c.ix = i0.x; c.iy = i0.y; c.iz = i0.z;
    return c;
}

/* Corner k (0..7, x fastest) of a cell: its weight and its flat index. */
inline float corner_weight(const cell_t *c, int k)
{
    int dx = k & 1, dy = (k >> 1) & 1, dz = k >> 2;
    return (dx ? c->f.x : 1.0f - c->f.x) * (dy ? c->f.y : 1.0f - c->f.y)
         * (dz ? c->f.z : 1.0f - c->f.z);
}

inline size_t corner_index(const cell_t *c, int k)
{
    return c->base + (size_t)(k & 1) + (size_t)((k >> 1) & 1) * c->sy + (size_t)(k >> 2) * c->sz;
}

/* The exact rule, corner by corner: a zero weight is skipped, a NaN vertex
 * with non-zero weight gives NaN. */
inline float sample_cell_exact(__global const float *vol, const cell_t *c)
{
    float acc = 0.0f;
    for (int k = 0; k < 8; ++k) {
        float w = corner_weight(c, k);
        if (w != 0.0f) {
            float s = vol[corner_index(c, k)];
            if (isnan(s)) return NAN;
            acc += w * s;
        }
    }
    return acc;
}

/* The trilinear value as seven lerps, x then y then z (a mad each), from
 * the cell's first vertex: the fast path, 1.4-1.8x the rate of a sum of
 * eight weighted corners on PoCL (docs/performance.md 2).  For finite data
 * it is the trilinear value to float rounding (it differs from the
 * weighted sum by an ulp or so); a NaN or Inf among the eight can make it NaN
 * (inf - inf, 0 * inf), and only then the exact rule decides (the slow
 * path), so the NaN and Inf rules of MODEL.md 5 hold as before. */
inline float sample_volume(__global const float *vol, const volume_t *v, float3 g)
{
    float3 l = g - convert_float3(v->off.xyz);
    int3 i0 = clamp(convert_int3(floor(l)), (int3)(0), max(v->dim.xyz - 2, (int3)(0)));
    float3 f = clamp(l - convert_float3(i0), 0.0f, 1.0f);
    int sy = v->dim.x, sz = v->dim.x * v->dim.y;
    __global const float *b = vol + ((size_t)i0.z * (size_t)sz + (size_t)(i0.x + sy * i0.y));
    float c00 = mad(f.x, b[1] - b[0], b[0]);
    float c10 = mad(f.x, b[sy + 1] - b[sy], b[sy]);
    float c01 = mad(f.x, b[sz + 1] - b[sz], b[sz]);
    float c11 = mad(f.x, b[sz + sy + 1] - b[sz + sy], b[sz + sy]);
    float c0 = mad(f.y, c10 - c00, c00), c1 = mad(f.y, c11 - c01, c01);
    float val = mad(f.z, c1 - c0, c0);
    if (isnan(val)) {
        cell_t c = cell_at(v, g);
        return sample_cell_exact(vol, &c);
    }
    return val;
}

/* Piecewise-linear lookup (MODEL.md 2): end values held; at a repeated u the
 * later point applies.  Returns (r, g, b, a); NaN maps to opacity 0. */
inline float4 tf_lookup(__constant const float *pts, const tf_t *tf, float s)
{
    if (isnan(s)) return (float4)(0.0f);
    float u = tf_u(tf, s);
    int n = tf->n;
    if (u < pts[0]) return vload4(0, pts + 1);
    int k = 0;
    while (k + 1 < n && pts[5 * (k + 1)] <= u) ++k;      /* last point with u_k <= u */
    if (k == n - 1) return vload4(0, pts + 5 * k + 1);
    float u0 = pts[5 * k], u1 = pts[5 * (k + 1)];
    float t = (u - u0) / (u1 - u0);                      /* u1 > u >= u0 here */
    return LERP(vload4(0, pts + 5 * k + 1), vload4(0, pts + 5 * (k + 1) + 1), t);
}

/* Optical depth of one step: a' = 1 - (1 - a)^r = -expm1(-tau), r = ds/unit. */
inline float optical_depth(float a, float r)
{
    return (a >= 1.0f) ? INFINITY : -r * log1p(-a);
}

/* What every kernel samples the transfer function through.  By default the
 * exact function: tf_sample is tf_lookup, (r, g, b, a), and sample_depth(a,
 * r) the optical depth of one step.  Built with TF_TABLE (transfer_function
 * .table = N, device_block.py tf_table), `pts` is instead N float4 entries
 * (r, g, b, tau1) at u = i / (N - 1), tau1 = -log1p(-a) the optical depth per
 * unit distance, interpolated linearly: no search over the points and no
 * log1p per sample, tau = r * tau1 (docs/performance.md gives its error).
 * An infinite tau1 (a = 1) stays infinite wherever it has weight.  View
 * rays read a second table of the same N points (view_sample), whose w is
 * the opacity of one view step, a' = 1 - (1 - a)^r_view, folded in on the
 * host: no transcendental per view sample at all. */
#ifdef TF_TABLE
inline float4 tf_table_at(__constant const float *tab, const tf_t *tf, float s)
{
    if (isnan(s)) return (float4)(0.0f);
    float u = tf_u(tf, s);
    float x = u * (float)(tf->n - 1);
    int i = min((int)x, tf->n - 2);
    float f = x - (float)i;
    __constant const float4 *e = (__constant const float4 *)tab;   /* 16-byte entries */
    float4 a = e[i], b = e[i + 1];
    float4 c;
    c.xyz = LERP(a.xyz, b.xyz, f);
    c.w = f == 0.0f ? a.w : (f == 1.0f ? b.w : (1.0f - f) * a.w + f * b.w);
    return c;
}

inline float4 tf_sample(__constant const float *pts, const tf_t *tf, float s)
{
    return tf_table_at(pts, tf, s);
}

inline float sample_depth(float tau1, float r)
{
    return tau1 * r;
}

/* The render kernel's extra argument, the view table, and its name there. */
#define VIEW_TABLE_ARG __constant const float *vtab,
#define VIEW_TABLE vtab
inline float4 view_sample(__constant const float *pts, __constant const float *vtab,
                          const tf_t *tf, float s)
{
    return tf_table_at(vtab, tf, s);
}

/* What ray_acc_add takes of a view sample of opacity w: a' itself. */
inline float view_step(float w, float r)
{
    return w;
}
#else
inline float4 tf_sample(__constant const float *pts, const tf_t *tf, float s)
{
    return tf_lookup(pts, tf, s);
}

inline float sample_depth(float a, float r)
{
    return optical_depth(a, r);
}

#define VIEW_TABLE_ARG
#define VIEW_TABLE 0
inline float4 view_sample(__constant const float *pts, __constant const float *unused,
                          const tf_t *tf, float s)
{
    return tf_lookup(pts, tf, s);
}

/* What ray_acc_add takes of a view sample of opacity a: its optical depth. */
inline float view_step(float a, float r)
{
    return optical_depth(a, r);
}
#endif

/* Compensated running sum (Kahan): sum[0] value, sum[1] compensation.  An
 * infinite depth (a = 1) is absorbing: once the sum is infinite it stays so
 * and the compensation is cleared, else the next finite x would make
 * comp = (inf - inf) - y = NaN and the sum NaN after it. */
inline void kahan_add(float *sum, float *comp, float x)
{
    if (isinf(x) || isinf(*sum)) { *sum = INFINITY; *comp = 0.0f; return; }
    float y = x - *comp;
    float t = *sum + y;
    *comp = (t - *sum) - y;
    *sum = t;
}

/* kahan_add where `on`, else nothing: the same operations on the same
 * values, as selects (no branch in a vectorised loop: sweep_lanes,
 * render_lanes). */
inline void kahan_lane(float *sum, float *comp, float x, int on)
{
    int inf = isinf(x) || isinf(*sum);
    float y = x - *comp;
    float t = *sum + y;
    float c = (t - *sum) - y;
    *comp = on ? (inf ? 0.0f : c) : *comp;
    *sum = on ? (inf ? INFINITY : t) : *sum;
}

/* Front-to-back compositing along a view ray (MODEL.md 3), premultiplied:
 * C += (1 - A) a'_k c_k with 1 - A = exp(-tau), tau the compensated optical
 * depth in front of the sample.  Every kernel and probe accumulates through
 * these.  With TF_TABLE the transmittance is a running product instead, T *=
 * 1 - a'_k, a'_k read from the view table (no exp, expm1 or compensated
 * sum per sample; docs/performance.md 2 gives its error). */
typedef struct {
    float3 C;
    float tau, comp;   /* the exact path's compensated optical depth */
    float T;           /* TF_TABLE: the transmittance in front */
    float T_stop;      /* TF_TABLE: exp(-ERT_TAU), once per ray (a library call) */
} ray_acc_t;

inline ray_acc_t ray_acc_init(void)
{
    ray_acc_t a;
    a.C = (float3)(0.0f);
    a.tau = 0.0f;
    a.comp = 0.0f;
    a.T = 1.0f;
#ifdef TF_TABLE
    a.T_stop = exp(-ERT_TAU);
#else
    a.T_stop = 0.0f;
#endif
    return a;
}

#ifdef TF_TABLE
/* Add a sample of step opacity ak (view_step) and colour rgb; returns 1
 * once the ray may stop (T below exp(-ERT_TAU)). */
inline int ray_acc_add(ray_acc_t *a, float ak, float3 rgb)
{
    a->C += a->T * ak * rgb;                 /* (1 - A) a'_k c_k, MODEL.md 3 */
    a->T *= 1.0f - ak;
    return a->T < a->T_stop;
}

inline float4 ray_acc_result(const ray_acc_t *a)
{
    return (float4)(a->C, 1.0f - a->T);
}
#else
/* Add a sample of optical depth tk (view_step) and colour rgb; returns 1
 * once the ray may stop (early termination, ERT_TAU). */
inline int ray_acc_add(ray_acc_t *a, float tk, float3 rgb)
{
    float ak = -expm1_neg(-tk);              /* a'_k, MODEL.md 2 */
    a->C += exp_neg(-a->tau) * ak * rgb;     /* (1 - A) a'_k c_k, MODEL.md 3 */
    kahan_add(&a->tau, &a->comp, tk);
    return a->tau > ERT_TAU;
}

inline float4 ray_acc_result(const ray_acc_t *a)
{
    return (float4)(a->C, -expm1_neg(-a->tau));
}
#endif

/* Ray-box clipping with the slab method: returns 1 and [t0, t1] (t1 >= t0)
 * if the ray o + t d meets the closed box [lo, hi].  A zero direction
 * component (either sign) never divides: the ray is inside that slab or not.
 * So is a subnormal one (|d| < FLT_MIN): its 1 / d is inf, and (lo - o) * inf
 * is NaN for an origin on the face, which fmin/fmax would drop, losing the
 * slab and missing the box; such a ray moves less than 1e-38 per unit t, so
 * it is parallel for every t that matters.  For a normal d, 1 / d is finite
 * and the slab distances are never NaN.  shadow_global.cl recomputes
 * (plane - o) * (1.0f / d) and compares it with t1 for equality: keep this
 * arithmetic as it is. */
inline int clip_ray(float3 o, float3 d, float3 lo, float3 hi, float *t0, float *t1)
{
    float a = -INFINITY, b = INFINITY;
    float oo[3] = {o.x, o.y, o.z}, dd[3] = {d.x, d.y, d.z};
    float ll[3] = {lo.x, lo.y, lo.z}, hh[3] = {hi.x, hi.y, hi.z};
    for (int i = 0; i < 3; ++i) {
        if (fabs(dd[i]) < FLT_MIN) {
            if (oo[i] < ll[i] || oo[i] > hh[i]) return 0;
        } else {
            float inv = 1.0f / dd[i];
            float ta = (ll[i] - oo[i]) * inv, tb = (hh[i] - oo[i]) * inv;
            a = fmax(a, fmin(ta, tb));
            b = fmin(b, fmax(ta, tb));
        }
    }
    *t0 = a; *t1 = b;
    return b >= a;
}

/* World box of the owned domain. */
inline void owned_box(const volume_t *v, float3 *lo, float3 *hi)
{
    float3 sp = 1.0f / v->inv_spacing.xyz;
    *lo = v->origin.xyz + convert_float3(v->own_lo.xyz) * sp;
    *hi = v->origin.xyz + convert_float3(v->own_hi.xyz) * sp;
}

/* Empty-space skipping: the held vertices are cut into macrocells of MACRO
 * cells a side; occ[m] is 0 where the transfer function gives opacity 0 to
 * every value in macrocell m (device_block.py `occupancy`, conservative).
 * A sample whose own index g falls in such a macrocell is transparent
 * whatever its value: the cell it interpolates (cell_at: floor(l), l = g -
 * off) lies inside macrocell floor(l / MACRO), the division by a power of
 * two being exact, so it needs no fetch.  After a transparent sample a ray
 * checks the macrocell of each next sample first (empty_macrocell, one byte
 * read) and jumps over an empty one (jump_past, once per macrocell):
 * it lands past the macrocell's exit t1, on the first sample after the last
 * one at or before t1 (n), where sample n lies inside the macrocell by more
 * than its float rounding could move it (jump_past), else on sample n, which
 * is then checked like any other (rounding may put it on either side of the
 * face).  The samples it passes over are transparent: the image is the one
 * without skipping, to the bit. */
#ifndef MACRO
#define MACRO 8
#endif
/* The coarse level: super-macrocells of SUPER^3 macrocells, empty where
 * all of theirs are (device_block.py super_occupancy), after the
 * macrocells in the same buffer (mdim.w = 1).  A ray that meets an empty
 * macrocell in an empty super-macrocell jumps over the super-macrocell:
 * one jump, not SUPER or more, across wide empty space. */
#ifndef SUPER
#define SUPER 4
#endif

typedef struct {
    __global const uchar *occ;   /* 0: no skipping */
    int4 mdim;                   /* macrocells per axis; w: OCC_SUPER | OCC_BOX, what follows */
} skip_t;
#define OCC_SUPER 1              /* the coarse level follows the macrocells */
#define OCC_BOX 2                /* then the occupied box (occupied_run) */

/* The super-macrocell of macrocell m: *S, and its flat index if it is
 * empty, else -1 (always -1 without the coarse level). */
inline int empty_super(const skip_t *sk, int3 m, int3 *S)
{
    if (!(sk->mdim.w & OCC_SUPER)) return -1;
    *S = m / SUPER;                              /* m >= 0 */
    int3 sd = (sk->mdim.xyz + SUPER - 1) / SUPER;
    int f = S->x + sd.x * (S->y + sd.y * S->z);
    return sk->occ[sk->mdim.x * sk->mdim.y * sk->mdim.z + f] ? -1 : f;
}

/* The macrocell of the cell that index g samples: *m, and its flat index
 * if it is empty, else -1 (always -1 without skipping). */
inline int empty_macrocell(const skip_t *sk, const volume_t *v, float3 g, int3 *m)
{
    if (sk->occ == 0) return -1;
    *m = clamp(convert_int3(floor((g - convert_float3(v->off.xyz)) / (float)MACRO)),
               (int3)(0), sk->mdim.xyz - 1);
    int f = m->x + sk->mdim.x * (m->y + sk->mdim.y * m->z);
    return sk->occ[f] ? -1 : f;
}

/* A ray's skipping state: `on` at the start and after a transparent sample
 * (check the macrocell before fetching), `last` the macrocell last jumped from,
 * `full_end` the last sample at or before the exit of the occupied
 * macrocell last checked (until there a check would find it occupied, so
 * none is made: at worst a sample a rounding beyond is fetched, not
 * checked, and fetching is never wrong), and the ray's 1 / d per axis, 0
 * where |d| < FLT_MIN (clip_ray's parallel axes: the ray never leaves
 * through them), made once per ray. */
typedef struct {
    int on, last, last_super, full_end;
    float3 inv_d;
    float inv_step;              /* 1 / step: a jump's sample index (jump_past) */
    float err;                   /* jump_past's bound on the rounding of a position */
} skip_state_t;

/* The ray o + t d with samples `step` apart through block v.  err: 2^-18
 * (32 float ulps) of the largest coordinate the ray's positions in the
 * block, their index and the macrocells' faces are made from (the ray's
 * origin and the held box), a bound on the rounding each carries. */
inline skip_state_t skip_start(const volume_t *v, float3 o, float3 d, float step,
                               const skip_t *sk)
{
    skip_state_t s;
    s.on = sk->occ != 0;                         /* the first sample: checked first */
    s.last = s.last_super = -1;
    s.full_end = -1;                             /* samples k >= 0 */
    s.inv_d = (float3)(fabs(d.x) < FLT_MIN ? 0.0f : 1.0f / d.x,
                       fabs(d.y) < FLT_MIN ? 0.0f : 1.0f / d.y,
                       fabs(d.z) < FLT_MIN ? 0.0f : 1.0f / d.z);
    s.inv_step = 1.0f / step;
    float3 sp = 1.0f / v->inv_spacing.xyz;
    float3 lo = v->origin.xyz + convert_float3(v->off.xyz) * sp;
    float3 hi = lo + convert_float3(v->dim.xyz - 1) * sp;
    float3 m = fmax(fabs(o), fmax(fabs(lo), fabs(hi)));
    s.err = 0x1p-18f * fmax(m.x, fmax(m.y, m.z));
    return s;
}

/* The world box of the held cells c0 .. c1 - 1 (counted from the held
 * block's first vertex; cut at its last vertex), widened by w cells a side:
 * a macrocell's, a super-macrocell's (cells_exit) or the occupied box's. */
inline void cells_box(const volume_t *v, int3 c0, int3 c1, float w, float3 *lo, float3 *hi)
{
    float3 sp = 1.0f / v->inv_spacing.xyz;
    float3 ilo = convert_float3(v->off.xyz + c0) - w;
    float3 ihi = convert_float3(min(v->off.xyz + c1, v->off.xyz + v->dim.xyz - 1)) + w;
    *lo = v->origin.xyz + ilo * sp;
    *hi = v->origin.xyz + ihi * sp;
}

/* The occupied box: the bounding box of the occupied macrocells, as six
 * ints (first and last macrocell per axis; first > last: none occupied)
 * after the two levels, at the next multiple of 4 bytes (device_block.py
 * `occupied_box`).  Every macrocell outside it is empty, so a point of the
 * held block more than half a cell outside its cells (float rounding at its
 * faces, as view_run's clip) lies in an empty macrocell and samples
 * transparent.  occupied_world_box: that box so widened, in world
 * coordinates (*lo > *hi on every axis where none is occupied); 0 where
 * there is none to cut to (skip_empty off, or the box is the block's). */
inline int occupied_world_box(const skip_t *sk, const volume_t *v, float3 *lo, float3 *hi)
{
    if (sk->occ == 0 || !(sk->mdim.w & OCC_BOX)) return 0;
    int3 sd = (sk->mdim.xyz + SUPER - 1) / SUPER;
    int at = sk->mdim.x * sk->mdim.y * sk->mdim.z + sd.x * sd.y * sd.z;
    __global const int *box = (__global const int *)(sk->occ + ((at + 3) & ~3));
    int3 first = (int3)(box[0], box[1], box[2]), last = (int3)(box[3], box[4], box[5]);
    if (first.x > last.x || first.y > last.y || first.z > last.z) {
        *lo = (float3)(INFINITY);
        *hi = (float3)(-INFINITY);
        return 1;
    }
    cells_box(v, first * MACRO, (last + 1) * MACRO, 0.5f, lo, hi);
    return 1;
}

/* The run k0 .. k1 of the ray o + t d cut to the samples within a step of
 * the occupied world box: those cut off are transparent (the image is the
 * same to the bit); the samples a run may hold outside the held block are
 * not owned, never taken.  Returns 0 if none is left. */
inline int occupied_run(const skip_t *sk, const volume_t *v, float3 o, float3 d, float step,
                        int *k0, int *k1)
{
    float3 lo, hi;
    if (!occupied_world_box(sk, v, &lo, &hi)) return *k0 <= *k1;
    float t0, t1;
    if (!(lo.x <= hi.x && clip_ray(o, d, lo, hi, &t0, &t1))) {
        *k1 = *k0 - 1;
        return 0;
    }
    *k0 = max(*k0, (int)floor(t0 / step) - 1);
    *k1 = min(*k1, (int)ceil(t1 / step) + 1);
    return *k0 <= *k1;
}

/* 1 if the segment a - b of the held block lies outside the box [lo, hi]
 * (occupied_world_box): every point of it samples transparent. */
inline int segment_outside(float3 lo, float3 hi, float3 a, float3 b)
{
    float3 smin = fmin(a, b), smax = fmax(a, b);
    return smax.x < lo.x || smax.y < lo.y || smax.z < lo.z
        || smin.x > hi.x || smin.y > hi.y || smin.z > hi.z;
}

/* The exit of the ray o + t d from the box [lo, hi]: clip_ray's t1, the
 * same arithmetic (each axis' far plane times the same 1 / d), without the
 * entry; a point of the box has t <= it.  *ie: |1 / d| of the axis it
 * leaves by (0 where it leaves by none). */
inline float box_exit_axis(float3 o, float3 d, float3 inv_d, float3 lo, float3 hi, float *ie)
{
    float3 far = select(lo, hi, d > 0.0f);
    float3 t = (far - o) * inv_d;
    t = select(t, (float3)(INFINITY), inv_d == 0.0f);
    float te = fmin(t.x, fmin(t.y, t.z));
    *ie = fabs(te == t.x ? inv_d.x : (te == t.y ? inv_d.y : inv_d.z));
    return te;
}

/* Where a ray at sample k inside an empty box goes on, the box's exit te
 * by the axis of |1 / d| ie (box_exit_axis): sample n + 1, n the last at t
 * <= te (from te / step, which may round either way: the test below is on
 * sample n itself), if sample n lies inside the box by more than the
 * rounding of its position and of te could carry it across the face (s->err
 * along that axis, so s->err ie along the ray, and 2^-20 te for te's own);
 * else n, which is then checked.  At least k + 1. */
inline int jump_past(const skip_state_t *s, float te, float ie, float step, int k)
{
    int n = (int)floor(te * s->inv_step);
    float margin = fabs(te) * 0x1p-20f + s->err * ie;
    return max(k + 1, (float)n * step < te - margin ? n + 1 : n);
}

/* The exit t of the ray o + t d from the box of n cells a side from held
 * cell c0 (cut at the held vertices), box_exit_axis of its world box. */
inline float cells_exit(const volume_t *v, int3 c0, int n, const skip_state_t *s, float3 o,
                        float3 d, float *ie)
{
    float3 lo, hi;
    cells_box(v, c0, c0 + n, 0.0f, &lo, &hi);
    return box_exit_axis(o, d, s->inv_d, lo, hi, ie);
}

/* The exit t of the ray o + t d from macrocell m. */
inline float macrocell_exit(const volume_t *v, int3 m, const skip_state_t *s, float3 o, float3 d,
                            float *ie)
{
    return cells_exit(v, m * MACRO, MACRO, s, o, d, ie);
}

/* Before fetching sample k at index g: 1 if it lies in an empty macrocell
 * (then *next is where to go on: a jump, once per macrocell), else 0. */
inline int skip_sample(skip_state_t *s, const skip_t *sk, const volume_t *v, float3 g,
                       float3 o, float3 d, float step, int k, int *next)
{
    if (!s->on) return 0;
    if (k <= s->full_end) { s->on = 0; return 0; }   /* the occupied macrocell last seen */
    int3 m;
    int f = empty_macrocell(sk, v, g, &m);
    float ie;
    if (f < 0) {
        s->on = 0;
        /* up to here no check: a sample a rounding beyond may be fetched */
        if (sk->occ != 0) s->full_end = (int)floor(macrocell_exit(v, m, s, o, d, &ie) * s->inv_step);
        return 0;
    }
    if (f == s->last) {
        *next = k + 1;
    } else {
        int3 S;
        int sf = empty_super(sk, m, &S);
        if (sf >= 0 && sf != s->last_super) {    /* over the whole super-macrocell */
            float t1 = cells_exit(v, S * (SUPER * MACRO), SUPER * MACRO, s, o, d, &ie);
            *next = jump_past(s, t1, ie, step, k);
            s->last_super = sf;
        } else {
            *next = jump_past(s, macrocell_exit(v, m, s, o, d, &ie), ie, step, k);
        }
    }
    s->last = f;
    return 1;
}

/* Rays in lanes (render.cl render_lanes): LANES_W rays (4 or 8, a build
 * define; 4 where none is given) in floatL / intL vectors, one lane per ray:
 * the same sample, the same ownership, the same table lookup as the one-ray
 * functions above, lane by lane, each component of a lane's float3 in its
 * own vector (x, y, z of LANES_W rays).  On a CPU, PoCL does not vectorise
 * the one-ray loop across work items; written this way it runs LANES_W rays
 * per SIMD instruction (docs/performance.md 2).  A lane's numbers are those
 * of the one-ray function on that ray (tests/test_lanes.py). */
#ifndef LANES_W
#define LANES_W 4
#endif
#if LANES_W != 4 && LANES_W != 8
#error "LANES_W is 4 or 8"
#endif
#define LCAT_(A_, B_) A_##B_
#define LCAT(A_, B_) LCAT_(A_, B_)
#define floatL LCAT(float, LANES_W)
#define intL LCAT(int, LANES_W)
#define vloadL LCAT(vload, LANES_W)
#define vstoreL LCAT(vstore, LANES_W)
#define convert_intL LCAT(convert_int, LANES_W)
#define convert_floatL LCAT(convert_float, LANES_W)

/* A private array's LANES_W values as a vector, and back: vloadL and
 * vstoreL inlined where the compiler is clang (the wheel's PoCL calls its
 * vloadn and vstoren out of line, which keeps every such array in memory:
 * fetch_lanes took 2.1x as long at width 8). */
#if defined(__clang__)
#define LANES_LOAD(NAME_, V_, S_) \
    inline V_ NAME_(const S_ *p) { V_ v; __builtin_memcpy(&v, p, sizeof v); return v; }
LANES_LOAD(lanes_loadf, floatL, float)
LANES_LOAD(lanes_loadi, intL, int)
#define lanes_store(V_, P_) \
    do { __typeof__(V_) lv_ = (V_); __builtin_memcpy((P_), &lv_, sizeof lv_); } while (0)
#else
#define lanes_loadf(P_) vloadL(0, (P_))
#define lanes_loadi(P_) vloadL(0, (P_))
#define lanes_store(V_, P_) vstoreL((V_), 0, (P_))
#endif

/* The pixels of a work item: a block of LANES_X columns by LANES_Y rows,
 * lane r at column r % LANES_X (kernels.py lanes_items): rays close in both
 * directions share cache lines, macrocells and shadow cells more often than
 * a row of LANES_W (2 x 4 against 8 x 1: render_lanes 1.1-1.2x on an AMD
 * EPYC, docs/performance.md 2). */
#ifndef LANES_X
#define LANES_X LANES_W
#endif
#if LANES_W % LANES_X != 0
#error "LANES_X divides LANES_W"
#endif
#define LANES_Y (LANES_W / LANES_X)
inline int2 lanes_pixel(int qx, int qy, int r)
{
    return (int2)(qx * LANES_X + r % LANES_X, qy * LANES_Y + r / LANES_X);
}

typedef struct { floatL x, y, z; } lanes3_t;

/* 1 if any lane of the mask m (-1 or 0 per lane) is set: OpenCL's any()
 * inlined at either width (PoCL's any() is a library call; the lanes'
 * loops test their masks every sample).  On x86 the lanes' sign bits in
 * one instruction (movmskps): clang reduces the loop below with shuffles
 * and ors instead, and render_lanes tests several masks a sample
 * (1.03-1.06x on the AMD EPYC, docs/performance.md 2). */
inline int lanes_mask(intL m)
{
#if defined(__AVX__) && LANES_W == 8
    return __builtin_ia32_movmskps256(as_float8(m));
#elif defined(__SSE__) && LANES_W == 4
    return __builtin_ia32_movmskps(as_float4(m));
#else
    int t[LANES_W], r = 0;
    lanes_store(m, t);
#pragma unroll
    for (int i = 0; i < LANES_W; ++i) r |= (t[i] < 0) << i;
    return r;
#endif
}

inline int lanes_any(intL m)
{
    return lanes_mask(m) != 0;
}

/* 1 if every lane of m is set. */
inline int lanes_all(intL m)
{
    return lanes_mask(m) == (1 << LANES_W) - 1;
}

inline lanes3_t lanes_index(const volume_t *v, lanes3_t p)
{
    lanes3_t g = {(p.x - v->origin.x) * v->inv_spacing.x, (p.y - v->origin.y) * v->inv_spacing.y,
                  (p.z - v->origin.z) * v->inv_spacing.z};
    return g;
}

/* pixel_ray for the lanes' pixels (i, j), the same operations lane by lane
 * (so the same bits). */
inline lanes3_t pixel_ray_lanes(const camera_t *cam, intL i, intL j)
{
    floatL xn = (2.0f * (convert_floatL(i) + 0.5f) / (float)cam->width - 1.0f) * cam->tan_x;
    floatL yn = (1.0f - 2.0f * (convert_floatL(j) + 0.5f) / (float)cam->height) * cam->tan_y;
    lanes3_t p = {cam->forward.x + xn * cam->right.x + yn * cam->up.x,
                  cam->forward.y + xn * cam->right.y + yn * cam->up.y,
                  cam->forward.z + xn * cam->right.z + yn * cam->up.z};
    floatL xx = p.x * p.x, yy = p.y * p.y, zz = p.z * p.z;
    floatL l2 = xx + yy;
    l2 = l2 + zz;
#ifdef OWN_MATH
    float l[LANES_W];                            /* __builtin_sqrtf lane by lane, as pixel_ray */
    lanes_store(l2, l);
    for (int r = 0; r < LANES_W; ++r) l[r] = __builtin_sqrtf(l[r]);
    floatL inv = 1.0f / lanes_loadf(l);
#else
    floatL inv = 1.0f / sqrt(l2);
#endif
    lanes3_t d = {p.x * inv, p.y * inv, p.z * inv};
    return d;
}

/* clip_ray per lane, the same arithmetic: a lane whose ray is parallel to
 * an axis' slab (|d| < FLT_MIN) and outside it misses; -1 where the lane's
 * ray meets the box, its entry and exit in *t0, *t1. */
#define CLIP_AXIS_LANES(X_) { \
        intL par = fabs(d.X_) < FLT_MIN; \
        int outside = o.X_ < lo.X_ || o.X_ > hi.X_; \
        hit &= ~(par & (intL)(outside ? -1 : 0)); \
        floatL inv = 1.0f / d.X_; \
        floatL ta = (lo.X_ - o.X_) * inv, tb = (hi.X_ - o.X_) * inv; \
        a = select(fmax(a, fmin(ta, tb)), a, par); \
        b = select(fmin(b, fmax(ta, tb)), b, par); }
inline intL clip_ray_lanes(float3 o, lanes3_t d, float3 lo, float3 hi, floatL *t0, floatL *t1)
{
    floatL a = -INFINITY, b = INFINITY;
    intL hit = (intL)(-1);
    CLIP_AXIS_LANES(x) CLIP_AXIS_LANES(y) CLIP_AXIS_LANES(z)
    *t0 = a; *t1 = b;
    return hit & (b >= a);
}
#undef CLIP_AXIS_LANES

/* occupied_run for the lanes of `hit` at once (the others' runs are left
 * as they are): clip_ray_lanes' bounds, clip_ray's arithmetic lane by lane,
 * so the same runs. */
inline void occupied_run_lanes(const skip_t *sk, const volume_t *v, float3 o, lanes3_t d,
                               float step, intL hit, intL *k0, intL *k1)
{
    float3 lo, hi;
    if (!occupied_world_box(sk, v, &lo, &hi)) return;
    floatL t0, t1;
    intL in = (lo.x <= hi.x ? (intL)(-1) : (intL)(0)) & clip_ray_lanes(o, d, lo, hi, &t0, &t1);
    intL a = max(*k0, convert_intL(floor(t0 / step)) - 1);
    intL b = min(*k1, convert_intL(ceil(t1 / step)) + 1);
    *k1 = select(*k1, select(*k0 - 1, b, in), hit);   /* missed: none (k1 = k0 - 1) */
    *k0 = select(*k0, select(*k0, a, in), hit);
}

/* The lanes' samples k, ray_point per lane: the same operations, so the
 * same positions (render_lanes' main loop, owned_run_lanes). */
inline lanes3_t lanes_ray_point(float3 o, lanes3_t d, intL k, float step)
{
    floatL t = convert_floatL(k) * step;
    lanes3_t p = {o.x + t * d.x, o.y + t * d.y, o.z + t * d.z};
    return p;
}

/* owns_axis per lane, the same tests: inside the slab; else on the lower
 * face its rule; else on the upper face its rule. */
inline intL owns_axis_lanes(floatL g, int lo, int hi, int lo_bound, int hi_bound, floatL d)
{
    float l = (float)lo, h = (float)hi;
    intL at_lo = lo_bound ? (intL)(-1) : (d >= 0.0f);
    intL at_hi = hi_bound ? (intL)(-1) : (d < 0.0f);
    intL face = select(select((intL)(0), at_hi, g == h), at_lo, g == l);
    return ((g > l) & (g < h)) | face;
}

inline intL owns_lanes(const volume_t *v, lanes3_t g, lanes3_t d)
{
    return owns_axis_lanes(g.x, v->own_lo.x, v->own_hi.x, v->own_lo.x == 0, v->closed.x, d.x)
         & owns_axis_lanes(g.y, v->own_lo.y, v->own_hi.y, v->own_lo.y == 0, v->closed.y, d.y)
         & owns_axis_lanes(g.z, v->own_lo.z, v->own_hi.z, v->own_lo.z == 0, v->closed.z, d.z);
}

/* owned_run for every lane at once: each lane's *ka .. *kb cut, from each
 * end inward, to its first and last owned sample, by the same tests on the
 * same positions (so the same runs).  In the scalar loop over the lanes
 * each ray's tests were about a fifth of a sparse render's time, as many
 * branches as slack samples (docs/performance.md 2). */
inline void owned_run_lanes(const volume_t *v, float3 o, lanes3_t d, float step, intL *ka,
                            intL *kb)
{
    intL a = *ka, b = *kb;
    intL go = a <= b;                            /* while (a <= b && !owns(a)) ++a */
    while (lanes_any(go = go & ~owns_lanes(v, lanes_index(v, lanes_ray_point(o, d, a, step)), d))) {
        a -= go;                                 /* -1 where set: a + 1 */
        go &= a <= b;
    }
    go = b > a;                                  /* while (b > a && !owns(b)) --b */
    while (lanes_any(go = go & ~owns_lanes(v, lanes_index(v, lanes_ray_point(o, d, b, step)), d))) {
        b += go;
        go &= b > a;
    }
    *ka = a;
    *kb = b;
}

/* A step of `step` along the lanes' directions d, in index space
 * (prefetch_cells_lanes' dg). */
inline lanes3_t lanes_index_step(const volume_t *v, lanes3_t d, float step)
{
    lanes3_t dg = {step * v->inv_spacing.x * d.x, step * v->inv_spacing.y * d.y,
                   step * v->inv_spacing.z * d.z};
    return dg;
}

/* The lanes' cells in a grid of rows and slices of sz values: each lane's
 * first vertex, from a 64-bit slice offset and a 32-bit one within (a
 * block of < 2^31 vertices per slice); cells_corner reads corner o of each
 * (the loops unroll: one load per lane, inserted into the vector). */
typedef struct { __global const float *b[LANES_W]; } cells_lanes_t;

inline cells_lanes_t cells_lanes(__global const float *grid, intL row, intL iz, int sz)
{
    int r_[LANES_W], z_[LANES_W];
    lanes_store(row, r_);
    lanes_store(iz, z_);
    cells_lanes_t c;
#pragma unroll
    for (int r = 0; r < LANES_W; ++r)
        c.b[r] = grid + ((size_t)z_[r] * (size_t)sz + (size_t)r_[r]);
    return c;
}

inline floatL cells_corner(const cells_lanes_t *c, int o)
{
    float t[LANES_W];
#pragma unroll
    for (int r = 0; r < LANES_W; ++r) t[r] = c->b[r][o];
    return lanes_loadf(t);
}

/* Corners o and o + 1 of each lane's cell (two values side by side), as
 * two vectors.  With clang: one 8-byte load a lane and the pairs put in
 * lanes by shuffles (at eight lanes: two lanes' pairs in 128 bits, two of
 * those in 256, then the even and the odd elements), where cells_corner
 * takes a load and an insert per value (PAIRS 0: as before, for A/B). */
#ifndef PAIRS
#define PAIRS 1
#endif
#if defined(__clang__) && PAIRS
typedef float cell_pair_t __attribute__((ext_vector_type(2), aligned(4)));
#define CELL_PAIR(C_, R_, O_) (*(__global const cell_pair_t *)((C_)->b[R_] + (O_)))
#endif
inline void cells_pair(const cells_lanes_t *c, int o, floatL *v0, floatL *v1)
{
#if defined(__clang__) && PAIRS && LANES_W == 8
    float4 ab = __builtin_shufflevector(CELL_PAIR(c, 0, o), CELL_PAIR(c, 1, o), 0, 1, 2, 3);
    float4 cd = __builtin_shufflevector(CELL_PAIR(c, 2, o), CELL_PAIR(c, 3, o), 0, 1, 2, 3);
    float4 ef = __builtin_shufflevector(CELL_PAIR(c, 4, o), CELL_PAIR(c, 5, o), 0, 1, 2, 3);
    float4 gh = __builtin_shufflevector(CELL_PAIR(c, 6, o), CELL_PAIR(c, 7, o), 0, 1, 2, 3);
    float8 y1 = __builtin_shufflevector(ab, ef, 0, 1, 2, 3, 4, 5, 6, 7);
    float8 y2 = __builtin_shufflevector(cd, gh, 0, 1, 2, 3, 4, 5, 6, 7);
    *v0 = __builtin_shufflevector(y1, y2, 0, 2, 8, 10, 4, 6, 12, 14);
    *v1 = __builtin_shufflevector(y1, y2, 1, 3, 9, 11, 5, 7, 13, 15);
#elif defined(__clang__) && PAIRS && LANES_W == 4
    float4 ab = __builtin_shufflevector(CELL_PAIR(c, 0, o), CELL_PAIR(c, 1, o), 0, 1, 2, 3);
    float4 cd = __builtin_shufflevector(CELL_PAIR(c, 2, o), CELL_PAIR(c, 3, o), 0, 1, 2, 3);
    *v0 = __builtin_shufflevector(ab, cd, 0, 2, 4, 6);
    *v1 = __builtin_shufflevector(ab, cd, 1, 3, 5, 7);
#else
    *v0 = cells_corner(c, o);
    *v1 = cells_corner(c, o + 1);
#endif
}

/* Values o and o + 3 of each lane's row of four (o = a cell row's x - 1,
 * at the block's inside): one 16-byte load a lane and a 4 x 4 transpose
 * by shuffles, where cells_corner takes a load and an insert per value. */
#if defined(__clang__) && PAIRS
typedef float cell_quad_t __attribute__((ext_vector_type(4), aligned(4)));
#define CELL_QUAD(C_, R_, O_) (*(__global const cell_quad_t *)((C_)->b[R_] + (O_)))
#endif
inline void cells_row_ends(const cells_lanes_t *c, int o, floatL *v0, floatL *v3)
{
#if defined(__clang__) && PAIRS && LANES_W == 8
    float8 ae = __builtin_shufflevector(CELL_QUAD(c, 0, o), CELL_QUAD(c, 4, o), 0, 1, 2, 3, 4, 5, 6, 7);
    float8 bf = __builtin_shufflevector(CELL_QUAD(c, 1, o), CELL_QUAD(c, 5, o), 0, 1, 2, 3, 4, 5, 6, 7);
    float8 cg = __builtin_shufflevector(CELL_QUAD(c, 2, o), CELL_QUAD(c, 6, o), 0, 1, 2, 3, 4, 5, 6, 7);
    float8 dh = __builtin_shufflevector(CELL_QUAD(c, 3, o), CELL_QUAD(c, 7, o), 0, 1, 2, 3, 4, 5, 6, 7);
    float8 t0 = __builtin_shufflevector(ae, bf, 0, 8, 1, 9, 4, 12, 5, 13);
    float8 t1 = __builtin_shufflevector(ae, bf, 2, 10, 3, 11, 6, 14, 7, 15);
    float8 t2 = __builtin_shufflevector(cg, dh, 0, 8, 1, 9, 4, 12, 5, 13);
    float8 t3 = __builtin_shufflevector(cg, dh, 2, 10, 3, 11, 6, 14, 7, 15);
    *v0 = __builtin_shufflevector(t0, t2, 0, 1, 8, 9, 4, 5, 12, 13);
    *v3 = __builtin_shufflevector(t1, t3, 2, 3, 10, 11, 6, 7, 14, 15);
#elif defined(__clang__) && PAIRS && LANES_W == 4
    float4 t0 = __builtin_shufflevector(CELL_QUAD(c, 0, o), CELL_QUAD(c, 1, o), 0, 4, 1, 5);
    float4 t1 = __builtin_shufflevector(CELL_QUAD(c, 0, o), CELL_QUAD(c, 1, o), 2, 6, 3, 7);
    float4 t2 = __builtin_shufflevector(CELL_QUAD(c, 2, o), CELL_QUAD(c, 3, o), 0, 4, 1, 5);
    float4 t3 = __builtin_shufflevector(CELL_QUAD(c, 2, o), CELL_QUAD(c, 3, o), 2, 6, 3, 7);
    *v0 = __builtin_shufflevector(t0, t2, 0, 1, 4, 5);
    *v3 = __builtin_shufflevector(t1, t3, 2, 3, 6, 7);
#else
    *v0 = cells_corner(c, o);
    *v3 = cells_corner(c, o + 3);
#endif
}

/* sample_volume, in lanes: the seven lerps per lane from the lanes' 64-bit
 * cell bases; a lane whose value is NaN takes the exact rule, as
 * sample_volume.  The cell's eight corners, as loaded, in c8[0 .. 7] (x
 * fastest: phong's gradient reads them too, phong_lanes). */
/* cell_at for the lanes' index g: each lane's cell (held indices, clamped)
 * and its fractions. */
inline void cell_lanes(const volume_t *v, lanes3_t g, intL *ix, intL *iy, intL *iz, floatL *fx,
                       floatL *fy, floatL *fz)
{
    floatL lx = g.x - (float)v->off.x, ly = g.y - (float)v->off.y, lz = g.z - (float)v->off.z;
    *ix = clamp(convert_intL(floor(lx)), 0, max(v->dim.x - 2, 0));
    *iy = clamp(convert_intL(floor(ly)), 0, max(v->dim.y - 2, 0));
    *iz = clamp(convert_intL(floor(lz)), 0, max(v->dim.z - 2, 0));
    *fx = clamp(lx - convert_floatL(*ix), 0.0f, 1.0f);
    *fy = clamp(ly - convert_floatL(*iy), 0.0f, 1.0f);
    *fz = clamp(lz - convert_floatL(*iz), 0.0f, 1.0f);
}

inline floatL sample_volume_lanes_at(__global const float *vol, const volume_t *v, lanes3_t g,
                                     floatL *c8)
{
    intL ix, iy, iz;
    floatL fx, fy, fz;
    cell_lanes(v, g, &ix, &iy, &iz, &fx, &fy, &fz);
    int sy = v->dim.x, sz = v->dim.x * v->dim.y;
    cells_lanes_t c = cells_lanes(vol, ix + sy * iy, iz, sz);
    floatL v0, v1, v2, v3, v4, v5, v6, v7;
    cells_pair(&c, 0, &v0, &v1);
    cells_pair(&c, sy, &v2, &v3);
    cells_pair(&c, sz, &v4, &v5);
    cells_pair(&c, sz + sy, &v6, &v7);
    c8[0] = v0; c8[1] = v1; c8[2] = v2; c8[3] = v3;
    c8[4] = v4; c8[5] = v5; c8[6] = v6; c8[7] = v7;
    floatL c00 = mad(fx, v1 - v0, v0), c10 = mad(fx, v3 - v2, v2);
    floatL c01 = mad(fx, v5 - v4, v4), c11 = mad(fx, v7 - v6, v6);
    floatL c0 = mad(fy, c10 - c00, c00), c1 = mad(fy, c11 - c01, c01);
    floatL val = mad(fz, c1 - c0, c0);
    if (lanes_any(isnan(val))) {             /* rare: the lanes' exact rule */
        float gv[3][LANES_W], out[LANES_W];
        lanes_store(g.x, gv[0]); lanes_store(g.y, gv[1]); lanes_store(g.z, gv[2]);
        lanes_store(val, out);
        for (int r = 0; r < LANES_W; ++r)
            if (isnan(out[r])) {
                cell_t cl = cell_at(v, (float3)(gv[0][r], gv[1][r], gv[2][r]));
                out[r] = sample_cell_exact(vol, &cl);
            }
        val = lanes_loadf(out);
    }
    return val;
}

inline floatL sample_volume_lanes(__global const float *vol, const volume_t *v, lanes3_t g)
{
    floatL c8[8];
    return sample_volume_lanes_at(vol, v, g, c8);
}

/* Software prefetch of the cells the lanes sample PREFETCH_STEPS steps
 * ahead (dg: a step in index space per lane), their four cache lines (the
 * cell's two rows in each of its two slices): eight rays' strided walks
 * through the volume are more than the hardware prefetcher follows
 * (render_lanes 1.04-1.07x on the AMD EPYC, docs/performance.md 2).  Only
 * clang's CPU targets (x86-64, AArch64); nothing elsewhere. */
#ifndef PREFETCH_STEPS
#define PREFETCH_STEPS 4
#endif
inline void prefetch_cells_lanes(__global const float *vol, const volume_t *v, lanes3_t g,
                                 lanes3_t dg)
{
#if defined(__clang__) && (defined(__x86_64__) || defined(__aarch64__)) && PREFETCH_STEPS > 0
    const float ahead = (float)PREFETCH_STEPS;
    intL ix = clamp(convert_intL(g.x + ahead * dg.x - (float)v->off.x), 0, max(v->dim.x - 2, 0));
    intL iy = clamp(convert_intL(g.y + ahead * dg.y - (float)v->off.y), 0, max(v->dim.y - 2, 0));
    intL iz = clamp(convert_intL(g.z + ahead * dg.z - (float)v->off.z), 0, max(v->dim.z - 2, 0));
    int sy = v->dim.x, sz = v->dim.x * v->dim.y;
    cells_lanes_t c = cells_lanes(vol, ix + sy * iy, iz, sz);
#pragma unroll
    for (int r = 0; r < LANES_W; ++r) {
        __builtin_prefetch(c.b[r]);
        __builtin_prefetch(c.b[r] + sy);
        __builtin_prefetch(c.b[r] + sz);
        __builtin_prefetch(c.b[r] + sz + sy);
    }
#endif
}

/* Trilinear shadow-grid lookup (shadow_lookup), in lanes: each lane's
 * eight corners gathered.  No path for lanes in one cell: reading a cell's
 * corners once and broadcasting them when every lane fell in it (before)
 * cost more in its test than it saved (render_lanes shadow 1.06-1.08x
 * faster without it, docs/performance.md 2). */
inline floatL shadow_lookup_lanes(__global const float *grid, int4 res, float3 lo, float3 hi,
                                  lanes3_t p)
{
    floatL qx = (p.x - lo.x) * ((float)(res.x - 1) / (hi.x - lo.x));
    floatL qy = (p.y - lo.y) * ((float)(res.y - 1) / (hi.y - lo.y));
    floatL qz = (p.z - lo.z) * ((float)(res.z - 1) / (hi.z - lo.z));
    intL ix = clamp(convert_intL(floor(qx)), 0, res.x - 2);
    intL iy = clamp(convert_intL(floor(qy)), 0, res.y - 2);
    intL iz = clamp(convert_intL(floor(qz)), 0, res.z - 2);
    floatL fx = clamp(qx - convert_floatL(ix), 0.0f, 1.0f);
    floatL fy = clamp(qy - convert_floatL(iy), 0.0f, 1.0f);
    floatL fz = clamp(qz - convert_floatL(iz), 0.0f, 1.0f);
    int L = res.x, LW = res.x * res.y;
    cells_lanes_t c = cells_lanes(grid, ix + L * iy, iz, LW);
    floatL s0, s1, s2, s3, s4, s5, s6, s7;
    cells_pair(&c, 0, &s0, &s1);
    cells_pair(&c, L, &s2, &s3);
    cells_pair(&c, LW, &s4, &s5);
    cells_pair(&c, LW + L, &s6, &s7);
    floatL c00 = LERP(s0, s1, fx), c10 = LERP(s2, s3, fx);
    floatL c01 = LERP(s4, s5, fx), c11 = LERP(s6, s7, fx);
    return LERP(LERP(c00, c10, fy), LERP(c01, c11, fy), fz);
}

/* The macrocell test of skip_sample, in lanes: the flat index of each
 * lane's macrocell (clamped as empty_macrocell) in *f, and -1 where it is
 * empty. */
inline intL empty_macrocell_lanes(const skip_t *sk, const volume_t *v, lanes3_t g,
                                  intL *mx, intL *my, intL *mz, intL *f)
{
    *mx = clamp(convert_intL(floor((g.x - (float)v->off.x) / (float)MACRO)), 0, sk->mdim.x - 1);
    *my = clamp(convert_intL(floor((g.y - (float)v->off.y) / (float)MACRO)), 0, sk->mdim.y - 1);
    *mz = clamp(convert_intL(floor((g.z - (float)v->off.z) / (float)MACRO)), 0, sk->mdim.z - 1);
    *f = *mx + sk->mdim.x * (*my + sk->mdim.y * *mz);
    int fi[LANES_W], oc[LANES_W];
    lanes_store(*f, fi);
#pragma unroll
    for (int r = 0; r < LANES_W; ++r) oc[r] = sk->occ[fi[r]];
    return lanes_loadi(oc) == 0;
}

/* One axis of box_exit_axis, in lanes: the far plane's t, inf where parallel. */
inline floatL box_exit_axis_lanes(float o, floatL d, floatL inv_d, floatL lo, floatL hi)
{
    floatL t = (select(lo, hi, d > 0.0f) - o) * inv_d;
    return select(t, (floatL)(INFINITY), inv_d == 0.0f);
}

/* macrocell_exit, in lanes (macrocell m per lane), with box_exit_axis' *ie. */
inline floatL macrocell_exit_lanes(const volume_t *v, intL mx, intL my, intL mz, lanes3_t inv_d,
                                   float3 o, lanes3_t d, floatL *ie)
{
    float3 sp = 1.0f / v->inv_spacing.xyz;
    floatL lx = convert_floatL(v->off.x + mx * MACRO);
    floatL ly = convert_floatL(v->off.y + my * MACRO);
    floatL lz = convert_floatL(v->off.z + mz * MACRO);
    floatL hx = fmin(lx + (float)MACRO, (float)(v->off.x + v->dim.x - 1));
    floatL hy = fmin(ly + (float)MACRO, (float)(v->off.y + v->dim.y - 1));
    floatL hz = fmin(lz + (float)MACRO, (float)(v->off.z + v->dim.z - 1));
    floatL tx = box_exit_axis_lanes(o.x, d.x, inv_d.x, v->origin.x + lx * sp.x, v->origin.x + hx * sp.x);
    floatL ty = box_exit_axis_lanes(o.y, d.y, inv_d.y, v->origin.y + ly * sp.y, v->origin.y + hy * sp.y);
    floatL tz = box_exit_axis_lanes(o.z, d.z, inv_d.z, v->origin.z + lz * sp.z, v->origin.z + hz * sp.z);
    floatL te = fmin(tx, fmin(ty, tz));
    *ie = fabs(select(select(inv_d.z, inv_d.y, te == ty), inv_d.x, te == tx));
    return te;
}

/* jump_past, in lanes (err: the rays' skip_state_t err, one eye and one
 * block for all lanes). */
inline intL jump_past_lanes(floatL te, floatL ie, float err, float step, float inv_step, intL k)
{
    intL n = convert_intL(floor(te * inv_step));
    floatL margin = fabs(te) * 0x1p-20f + err * ie;
    return max(k + 1, select(n, n + 1, convert_floatL(n) * step < te - margin));
}

/* span_tf_u in lanes: each lane's u, by the same operations (so the same
 * bits); 0 for NaN. */
inline floatL lanes_tf_u(const tf_t *tf, floatL s)
{
    floatL u;
    TF_U(tf, u, s);
    return select(u, (floatL)(0.0f), isnan(s));
}

/* 1 where every lane of `act` samples the transfer function below its
 * transparent start, so that its lookup would give opacity 0 there: with
 * the table, at x = u (n - 1) below tf->table_clear (tf_table_at_lanes' x:
 * both entries it reads are of opacity 0); with the exact function, at u
 * below u_clear (span_tf_clear_below).  render_lanes then skips the lookup
 * (docs/performance.md 2). */
inline int lanes_tf_clear(const tf_t *tf, floatL s, intL act, float u_clear)
{
    floatL u = lanes_tf_u(tf, s);
#ifdef TF_TABLE
    return lanes_all(~act | (u * (float)(tf->n - 1) < tf->table_clear));
#else
    return lanes_all(~act | (u < u_clear));
#endif
}

#ifdef TF_TABLE
/* tf_table_at, in lanes, as (r, g, b) and w; NaN values give 0.  Each
 * lane's two 16-byte entries, then the channels lane by lane.  With clang
 * the two entries are one unaligned 32-byte load a lane (entries i and
 * i + 1 lie side by side) and the channels come out of a transpose by
 * shuffles, as AVX's 8 x 8 one (unpack, shuffle, 128-bit permute): what
 * clang made of the lane-by-lane code was about 150 shuffles, blends and
 * broadcasts a step (render_lanes none and shadow 1.05-1.12x with the table,
 * docs/performance.md 2).  The same values, so the same bits. */
#if defined(__clang__)
typedef float tf_row_t __attribute__((ext_vector_type(8), aligned(4)));
#define TF_UNPLO(A_, B_) __builtin_shufflevector(A_, B_, 0, 8, 1, 9, 4, 12, 5, 13)
#define TF_UNPHI(A_, B_) __builtin_shufflevector(A_, B_, 2, 10, 3, 11, 6, 14, 7, 15)
#define TF_SHLO(A_, B_) __builtin_shufflevector(A_, B_, 0, 1, 8, 9, 4, 5, 12, 13)
#define TF_SHHI(A_, B_) __builtin_shufflevector(A_, B_, 2, 3, 10, 11, 6, 7, 14, 15)
#define TF_ROW(I_) (*(__constant const tf_row_t *)(tab + 4 * (I_)))

/* Lanes r0 .. r3's rows (lo.rgba, hi.rgba) as four vectors, channel c of
 * the four lanes in elements 0-3 of s[c] and channel c + 4 in 4-7. */
inline void tf_rows4(float8 r0, float8 r1, float8 r2, float8 r3, float8 *s)
{
    float8 t0 = TF_UNPLO(r0, r1), t1 = TF_UNPHI(r0, r1);
    float8 t2 = TF_UNPLO(r2, r3), t3 = TF_UNPHI(r2, r3);
    s[0] = TF_SHLO(t0, t2); s[1] = TF_SHHI(t0, t2);
    s[2] = TF_SHLO(t1, t3); s[3] = TF_SHHI(t1, t3);
}
#endif

inline void tf_table_at_lanes(__constant const float *tab, const tf_t *tf, floatL s,
                              lanes3_t *rgb, floatL *w)
{
    intL bad = isnan(s);
    floatL u = lanes_tf_u(tf, s);
    floatL x = u * (float)(tf->n - 1);
    intL i = clamp(convert_intL(x), 0, tf->n - 2);
    floatL f = x - convert_floatL(i);
    int ii[LANES_W];
    lanes_store(i, ii);
    floatL lo[4], hi[4];                         /* (r, g, b, a) of entries i and i + 1 */
#if defined(__clang__)
    float8 a[4];
    tf_rows4(TF_ROW(ii[0]), TF_ROW(ii[1]), TF_ROW(ii[2]), TF_ROW(ii[3]), a);
#if LANES_W == 8
    float8 b[4];
    tf_rows4(TF_ROW(ii[4]), TF_ROW(ii[5]), TF_ROW(ii[6]), TF_ROW(ii[7]), b);
#pragma unroll
    for (int c = 0; c < 4; ++c) {                /* the 128-bit halves joined */
        lo[c] = __builtin_shufflevector(a[c], b[c], 0, 1, 2, 3, 8, 9, 10, 11);
        hi[c] = __builtin_shufflevector(a[c], b[c], 4, 5, 6, 7, 12, 13, 14, 15);
    }
#else
#pragma unroll
    for (int c = 0; c < 4; ++c) { lo[c] = a[c].lo; hi[c] = a[c].hi; }
#endif
#else
    __constant const float4 *e = (__constant const float4 *)tab;   /* 16-byte entries */
    float a[4][LANES_W], c[4][LANES_W];
#pragma unroll
    for (int r = 0; r < LANES_W; ++r) {
        float4 l = e[ii[r]], h = e[ii[r] + 1];
        a[0][r] = l.x; a[1][r] = l.y; a[2][r] = l.z; a[3][r] = l.w;
        c[0][r] = h.x; c[1][r] = h.y; c[2][r] = h.z; c[3][r] = h.w;
    }
#pragma unroll
    for (int k = 0; k < 4; ++k) { lo[k] = lanes_loadf(a[k]); hi[k] = lanes_loadf(c[k]); }
#endif
    floatL zero = (floatL)(0.0f);
    rgb->x = select(LERP(lo[0], hi[0], f), zero, bad);
    rgb->y = select(LERP(lo[1], hi[1], f), zero, bad);
    rgb->z = select(LERP(lo[2], hi[2], f), zero, bad);
    floatL aw = lo[3], cw = hi[3];
    floatL mid = (1.0f - f) * aw + f * cw;
    *w = select(select(select(mid, cw, f == 1.0f), aw, f == 0.0f), zero, bad);
}
#endif

/* One span of a ray (render.cl render_spans): the one-ray functions above
 * for sample k, written over scalars only, each the same arithmetic as its
 * float3 original (ray_point, world_to_index, sample_volume's fast path,
 * tf_table_at, shadow_lookup), so that a loop over a span's samples has no
 * vector types and no branches and a compiler can vectorise it along the
 * ray (LLVM's loop vectoriser widens scalar code only).  Cell indices are
 * 32-bit: blocks of fewer than 2^31 held vertices. */
typedef struct {
    float ox, oy, oz, dx, dy, dz, step;
    float gx, gy, gz, sx, sy, sz;     /* origin and inv_spacing */
} span_ray_t;

inline span_ray_t span_ray(const volume_t *v, float3 o, float3 d, float step)
{
    span_ray_t r = {o.x, o.y, o.z, d.x, d.y, d.z, step,
                    v->origin.x, v->origin.y, v->origin.z,
                    v->inv_spacing.x, v->inv_spacing.y, v->inv_spacing.z};
    return r;
}

/* ray_point(o, d, k, step), per axis. */
inline void span_point(const span_ray_t *r, int k, float *x, float *y, float *z)
{
    float t = (float)k * r->step;
    *x = r->ox + t * r->dx;
    *y = r->oy + t * r->dy;
    *z = r->oz + t * r->dz;
}

/* world_to_index(v, ray_point(o, d, k, step)), per axis. */
inline void span_index(const span_ray_t *r, int k, float *gx, float *gy, float *gz)
{
    float x, y, z;
    span_point(r, k, &x, &y, &z);
    *gx = (x - r->gx) * r->sx;
    *gy = (y - r->gy) * r->sy;
    *gz = (z - r->gz) * r->sz;
}

/* cell_at for global index (gx, gy, gz): the flat index of the cell's first
 * held vertex (32-bit) and the fractions. */
inline int span_cell(const volume_t *v, float gx, float gy, float gz, float *fx, float *fy,
                     float *fz)
{
    float lx = gx - (float)v->off.x, ly = gy - (float)v->off.y, lz = gz - (float)v->off.z;
    int ix = clamp((int)floor(lx), 0, max(v->dim.x - 2, 0));
    int iy = clamp((int)floor(ly), 0, max(v->dim.y - 2, 0));
    int iz = clamp((int)floor(lz), 0, max(v->dim.z - 2, 0));
    *fx = clamp(lx - (float)ix, 0.0f, 1.0f);
    *fy = clamp(ly - (float)iy, 0.0f, 1.0f);
    *fz = clamp(lz - (float)iz, 0.0f, 1.0f);
    return iz * (v->dim.x * v->dim.y) + (ix + v->dim.x * iy);
}

/* sample_volume's fast path (its seven lerps), NaN where that is NaN: the
 * caller then takes sample_volume's exact rule. */
inline float span_sample(__global const float *vol, const volume_t *v, float gx, float gy, float gz)
{
    float fx, fy, fz;
    int b = span_cell(v, gx, gy, gz, &fx, &fy, &fz);
    int sy = v->dim.x, sz = v->dim.x * v->dim.y;
    float c00 = mad(fx, vol[b + 1] - vol[b], vol[b]);
    float c10 = mad(fx, vol[b + sy + 1] - vol[b + sy], vol[b + sy]);
    float c01 = mad(fx, vol[b + sz + 1] - vol[b + sz], vol[b + sz]);
    float c11 = mad(fx, vol[b + sz + sy + 1] - vol[b + sz + sy], vol[b + sz + sy]);
    float c0 = mad(fy, c10 - c00, c00), c1 = mad(fy, c11 - c01, c01);
    return mad(fz, c1 - c0, c0);
}

/* shadow_lookup at (x, y, z). */
inline float span_shadow_lookup(__global const float *grid, int4 res, float3 lo, float3 hi,
                                float x, float y, float z)
{
    float qx = (x - lo.x) * ((float)(res.x - 1) / (hi.x - lo.x));
    float qy = (y - lo.y) * ((float)(res.y - 1) / (hi.y - lo.y));
    float qz = (z - lo.z) * ((float)(res.z - 1) / (hi.z - lo.z));
    int ix = clamp((int)floor(qx), 0, res.x - 2);
    int iy = clamp((int)floor(qy), 0, res.y - 2);
    int iz = clamp((int)floor(qz), 0, res.z - 2);
    float fx = clamp(qx - (float)ix, 0.0f, 1.0f);
    float fy = clamp(qy - (float)iy, 0.0f, 1.0f);
    float fz = clamp(qz - (float)iz, 0.0f, 1.0f);
    int L = res.x, LW = res.x * res.y;
    int b = iz * LW + (ix + L * iy);
    float c00 = LERP(grid[b], grid[b + 1], fx);
    float c10 = LERP(grid[b + L], grid[b + L + 1], fx);
    float c01 = LERP(grid[b + LW], grid[b + LW + 1], fx);
    float c11 = LERP(grid[b + LW + L], grid[b + LW + L + 1], fx);
    return LERP(LERP(c00, c10, fy), LERP(c01, c11, fy), fz);
}

#ifdef TF_TABLE
/* tf_table_at(tab, tf, s) as (r, g, b, w), without branches: NaN gives 0. */
inline void span_view_sample(__constant const float *tab, const tf_t *tf, float s,
                             float *r, float *g, float *b, float *w)
{
    int bad = isnan(s);
    float u = bad ? 0.0f : tf_u(tf, s);
    float x = u * (float)(tf->n - 1);
    int i = min((int)x, tf->n - 2);
    float f = x - (float)i;
    /* 16-byte entries, read by int index: the vectoriser then gathers eight
     * lanes with 32-bit indices (pointer arithmetic gave 64-bit addresses,
     * four lanes a gather). */
    int e = 4 * i;
    float mid = (1.0f - f) * tab[e + 3] + f * tab[e + 7];
    *r = bad ? 0.0f : LERP(tab[e], tab[e + 4], f);
    *g = bad ? 0.0f : LERP(tab[e + 1], tab[e + 5], f);
    *b = bad ? 0.0f : LERP(tab[e + 2], tab[e + 6], f);
    *w = bad ? 0.0f : (f == 0.0f ? tab[e + 3] : (f == 1.0f ? tab[e + 7] : mid));
}
#endif

#if defined(TF_POINTS) && !defined(TF_TABLE)
/* tf_lookup (MODEL.md 2) without branches, for a span's sample: over the
 * points in order (P, the TF_POINTS points copied to private memory, the
 * loop unrolled: all in registers) keep the segment of the last point at
 * or below u, then take an end's values or the segment's lerp: the same
 * operations on the same values as tf_lookup.  TF_POINTS is fixed at build
 * time (render/__init__.py, kernels.py span_defines). */
#define PLAST (TF_POINTS - 1)
#define PT1 (TF_POINTS > 1 ? 1 : 0)
inline void span_tf_points(__constant const float *pts, float *P)
{
    for (int c = 0; c < 5 * TF_POINTS; ++c) P[c] = pts[c];
}

inline float span_tf_u(const tf_t *tf, float s)
{
    return isnan(s) ? 0.0f : tf_u(tf, s);
}

/* One channel of span_tf_lookup from its candidates, already loaded: the
 * first point's value below the points, the last's at or past the last,
 * else the segment's lerp; 0 for NaN. */
inline float span_tf_channel(int bad, int below, int end, float first, float last, float mid)
{
    float c = end ? last : mid;
    c = below ? first : c;
    return bad ? 0.0f : c;
}

inline void span_tf_lookup(const float *P, const tf_t *tf, float s, float *r, float *g,
                           float *b, float *a)
{
    int bad = isnan(s);
    float u = span_tf_u(tf, s);
    float ulo = P[0], uhi = P[5 * PT1];
    float r0 = P[1], g0 = P[2], b0 = P[3], a0 = P[4];
    float r1 = P[5 * PT1 + 1], g1 = P[5 * PT1 + 2], b1 = P[5 * PT1 + 3], a1 = P[5 * PT1 + 4];
#pragma unroll
    for (int p = 1; p < TF_POINTS - 1; ++p) {
        int at = P[5 * p] <= u;
        ulo = at ? P[5 * p] : ulo; uhi = at ? P[5 * p + 5] : uhi;
        r0 = at ? P[5 * p + 1] : r0; g0 = at ? P[5 * p + 2] : g0;
        b0 = at ? P[5 * p + 3] : b0; a0 = at ? P[5 * p + 4] : a0;
        r1 = at ? P[5 * p + 6] : r1; g1 = at ? P[5 * p + 7] : g1;
        b1 = at ? P[5 * p + 8] : b1; a1 = at ? P[5 * p + 9] : a1;
    }
    float t = (u - ulo) / (uhi - ulo);
    int below = u < P[0], end = P[5 * PLAST] <= u;
    /* Each channel chosen from values already loaded (span_tf_channel),
     * then stored once: written as nested ?: on the points and stored, the
     * compiler splits the store by case and the vectorised loop stores each
     * case masked (vmaskmovps: slow on AMD's Zen 3, docs/performance.md 2). */
#define SPAN_TF(L0_, L1_, C_) \
    span_tf_channel(bad, below, end, P[C_], P[5 * PLAST + C_], LERP(L0_, L1_, t))
    float cr = SPAN_TF(r0, r1, 1), cg = SPAN_TF(g0, g1, 2);
    float cb = SPAN_TF(b0, b1, 3), ca = SPAN_TF(a0, a1, 4);
#undef SPAN_TF
    *r = cr; *g = cg; *b = cb; *a = ca;
}

/* The opacity alone (the light rays'). */
inline float span_tf_alpha(const float *P, const tf_t *tf, float s)
{
    float u = span_tf_u(tf, s);
    float ulo = P[0], uhi = P[5 * PT1], a0 = P[4], a1 = P[5 * PT1 + 4];
#pragma unroll
    for (int p = 1; p < TF_POINTS - 1; ++p) {
        int at = P[5 * p] <= u;
        ulo = at ? P[5 * p] : ulo; uhi = at ? P[5 * p + 5] : uhi;
        a0 = at ? P[5 * p + 4] : a0; a1 = at ? P[5 * p + 9] : a1;
    }
    float t = (u - ulo) / (uhi - ulo);
    return isnan(s) ? 0.0f : (u < P[0] ? P[4] : (P[5 * PLAST] <= u ? P[5 * PLAST + 4]
                                                                   : LERP(a0, a1, t)));
}

/* The exact function's transparent start: below the returned u, every
 * point before it has opacity 0, so span_tf_lookup gives opacity 0 there
 * (below the first point, its opacity; else a segment between two such
 * points, which the lookup picks with ulo <= u < uhi).  It is the point
 * before the first of non-zero opacity (strictly below it: a step there
 * may start at the same u), -1 where the first point's opacity is not 0.
 * render_lanes skips the lookup where every active lane's u is below it. */
inline float span_tf_clear_below(const float *P)
{
    int j = 0;
    while (j < TF_POINTS && !(P[5 * j + 4] > 0.0f)) ++j;
    return j > 0 ? P[5 * (j - 1)] : -1.0f;
}
#endif

/* The owned samples *k0 .. *k1 of the ray o + (k step) d whose clip to the
 * block (widened by half a cell) is t0 .. t1, within a step of the occupied
 * box (light_run's and render.cl view_run's): the samples a step beyond
 * the clip, cut to the box, then to the owned run; 0 if there are none. */
inline int clipped_run(const volume_t *v, const skip_t *sk, float3 o, float3 d, float step,
                       float t0, float t1, int *k0, int *k1)
{
    *k0 = max(0, (int)floor(t0 / step) - 1);
    *k1 = (int)ceil(t1 / step) + 1;
    return occupied_run(sk, v, o, d, step, k0, k1) && owned_run(v, o, d, step, *k0, *k1, k0, k1);
}

/* The owned samples *k0 .. *k1 of the light ray o + s dir, 0 <= s < dist,
 * s_k = k step (ray_depth's), within a step of the occupied box (sk's:
 * occupied_run; sk->occ 0: no cut): the clip widened by half a cell, so
 * that float rounding in it never drops an owned sample, cut to the box,
 * then ownership decided exactly at the run's ends (owned_run); 0 if there
 * are none.  The box first: a ray that misses it makes no ownership tests
 * (sparse hydrogen's march 1.15x), and the run is the same, as the owned
 * samples are one run (owned_run) and the cut keeps a run of the clip's. */
inline int light_run(const volume_t *v, const skip_t *sk, float3 o, float3 dir, float dist,
                     float step, int *k0, int *k1)
{
    float3 lo, hi, sp = 1.0f / v->inv_spacing.xyz;
    owned_box(v, &lo, &hi);
    float t0, t1;
    if (!clip_ray(o, dir, lo - 0.5f * sp, hi + 0.5f * sp, &t0, &t1)) return 0;
    t1 = fmin(t1, dist);
    if (t1 < 0.0f) return 0;
    return clipped_run(v, sk, o, dir, step, t0, t1, k0, k1);
}

/* A light sample's opacity for ray_depth and the sweep's segments in
 * spans: the light table's w (tau1), or the exact function's alpha from
 * the points P (SPAN_TF_POINTS declares and fills P; none with the table). */
#ifdef TF_TABLE
#define SPAN_TF_POINTS(P_, PTS_) const float *P_ = 0
#elif defined(TF_POINTS)
#define SPAN_TF_POINTS(P_, PTS_) float P_[5 * TF_POINTS]; span_tf_points((PTS_), P_)
#endif
#if defined(TF_TABLE) || defined(TF_POINTS)
inline float span_light_w(__constant const float *pts, const float *P, const tf_t *tf, float s)
{
#ifdef TF_TABLE
    float r, g, b, w;
    span_view_sample(pts, tf, s, &r, &g, &b, &w);
    return w;
#else
    return span_tf_alpha(P, tf, s);
#endif
}
#endif

/* Built with COUNT_LIGHT_SAMPLES (miniapp-bench only: MarchLocal.count_samples)
 * ray_depth returns the number of samples it took (fetched, after skipping,
 * up to where it stops) in place of the depth. */
#ifdef COUNT_LIGHT_SAMPLES
#define LIGHT_TAKEN_INIT int taken = 0
#define LIGHT_TAKEN_ADD ++taken
#define LIGHT_DEPTH(TAU_) ((float)taken)
#else
#define LIGHT_TAKEN_INIT
#define LIGHT_TAKEN_ADD
#define LIGHT_DEPTH(TAU_) (TAU_)
#endif

#if defined(SPAN_DEPTH) && (defined(TF_TABLE) || defined(TF_POINTS))
/* ray_depth with its samples in spans of SPAN_DEPTH (a CPU device,
 * kernels.py span_defines): each span's values and depths in loops over
 * scalars that the compiler vectorises along the light ray (as
 * render_spans), then the compensated sum over the span's opaque samples in
 * order, stopping where ray_depth stops: the same depth to the bit.  Empty
 * space is checked at a span's first sample past the occupied macrocell
 * last seen; a span may run into an empty one (transparent samples add
 * nothing, as in ray_depth). */
inline float ray_depth(__global const float *vol, const volume_t *v, const skip_t *sk,
                       __constant const float *pts, const tf_t *tf,
                       float3 o, float3 dir, float dist, float step, float r)
{
    int k0, k1;
    if (!light_run(v, sk, o, dir, dist, step, &k0, &k1)) return 0.0f;
    float tau = 0.0f, comp = 0.0f;
    LIGHT_TAKEN_INIT;
    skip_state_t skip = skip_start(v, o, dir, step, sk);
    span_ray_t ray = span_ray(v, o, dir, step);
    SPAN_TF_POINTS(P, pts);
    for (int k = k0, next = k0; k <= k1; k = next) {
        next = k + 1;
        if (!((float)k * step < dist)) break;
        if (sk->occ != 0 && k > skip.full_end) {   /* past the occupied macrocell */
            skip.on = 1;
            float3 g = world_to_index(v, ray_point(o, dir, k, step));
            if (skip_sample(&skip, sk, v, g, o, dir, step, k, &next)) continue;
        }
        int kend = min(k1, k + SPAN_DEPTH - 1);
        float val[SPAN_DEPTH], a[SPAN_DEPTH];
        int nan_any = 0;
        for (int q = 0; q < SPAN_DEPTH; ++q) {   /* vectorised */
            float gx, gy, gz;
            span_index(&ray, min(k + q, kend), &gx, &gy, &gz);
            float s = span_sample(vol, v, gx, gy, gz);
            val[q] = s;
            nan_any |= isnan(s);
        }
        float dq[SPAN_DEPTH];
        /* The opacities, vectorised apart from the fetches (render_spans'
         * reason).  A clear span adds nothing: no depths, no sum (2-4 %);
         * a NaN may be opaque by the exact rule, and without skipping
         * (render.skip_empty = false) every span does all its work. */
        int opaque = nan_any || sk->occ == 0;
        for (int q = 0; q < SPAN_DEPTH; ++q) {
            a[q] = span_light_w(pts, P, tf, val[q]);
            opaque |= a[q] > 0.0f;
        }
        if (!opaque) {
#ifdef COUNT_LIGHT_SAMPLES
            for (int q = k; q <= kend && (float)q * step < dist; ++q) ++taken;   /* classified */
#endif
            next = kend + 1;
            continue;
        }
        /* the depths of every sample, transparent ones too: with the exact
         * function 12-13 % faster on the dense scenes than a log1p per
         * opaque sample in the loop below (docs/performance.md 2) */
        for (int q = 0; q < SPAN_DEPTH; ++q)
            dq[q] = sample_depth(a[q], r);
        if (nan_any)                             /* rare: the exact rule (sample_volume) */
            for (int q = 0; q <= kend - k; ++q)
                if (isnan(val[q])) {
                    a[q] = tf_sample(pts, tf, sample_volume(vol, v,
                                     world_to_index(v, ray_point(o, dir, k + q, step)))).w;
                    dq[q] = sample_depth(a[q], r);
                }
        for (int q = 0; q <= kend - k; ++q) {    /* in order, as ray_depth */
            if (!((float)(k + q) * step < dist)) return LIGHT_DEPTH(tau);
            LIGHT_TAKEN_ADD;
            if (a[q] > 0.0f) {
                kahan_add(&tau, &comp, dq[q]);
                if (tau > ERT_TAU) return LIGHT_DEPTH(tau);
            }
        }
        next = kend + 1;
    }
    return LIGHT_DEPTH(tau);
}
#else
/* Optical depth along the light ray o + s dir, 0 <= s < dist, through the
 * owned domain only (MODEL.md 4): samples s_k = k * step from o, owned by
 * this block.  The clip only bounds the loop (one step of slack each side);
 * ownership is decided per sample, at the ends of the run (owned_run).  Stops past ERT_TAU; jumps over empty
 * macrocells when sk->occ is given. */
inline float ray_depth(__global const float *vol, const volume_t *v, const skip_t *sk,
                       __constant const float *pts, const tf_t *tf,
                       float3 o, float3 dir, float dist, float step, float r)
{
    int k0, k1;
    if (!light_run(v, sk, o, dir, dist, step, &k0, &k1)) return 0.0f;
    float tau = 0.0f, comp = 0.0f;
    LIGHT_TAKEN_INIT;
    skip_state_t skip = skip_start(v, o, dir, step, sk);
    for (int k = k0, next = k0; k <= k1; k = next) {
        next = k + 1;
        if (!((float)k * step < dist)) break;
        float3 p = ray_point(o, dir, k, step);
        float3 g = world_to_index(v, p);
        if (skip_sample(&skip, sk, v, g, o, dir, step, k, &next)) continue;
        LIGHT_TAKEN_ADD;
        float a = tf_sample(pts, tf, sample_volume(vol, v, g)).w;
        if (a > 0.0f) {
            kahan_add(&tau, &comp, sample_depth(a, r));
            if (tau > ERT_TAU) break;
        } else {
            skip.on = 1;                     /* transparent: look for empty space */
        }
    }
    return LIGHT_DEPTH(tau);
}
#endif

/* Optical depth of light l's ray to x through the owned domain. */
inline float light_depth_skip(__global const float *vol, const volume_t *v, const skip_t *sk,
                              __constant const float *pts, const tf_t *tf,
                              const light_t *l, float3 x)
{
    float3 o, dir;
    float dist;
    if (!light_ray(l, x, &o, &dir, &dist)) return 0.0f;
    return ray_depth(vol, v, sk, pts, tf, o, dir, dist, l->step, l->r);
}

inline float light_depth(__global const float *vol, const volume_t *v,
                         __constant const float *pts, const tf_t *tf,
                         const light_t *l, float3 x)
{
    skip_t none = {0, (int4)(1)};
    return light_depth_skip(vol, v, &none, pts, tf, l, x);
}

/* Trilinear interpolation in a shadow grid of res vertices spanning [lo, hi]
 * (MODEL.md 6); layout x fastest: index i + L (j + W k). */
inline float shadow_lookup(__global const float *grid, int4 res, float3 lo, float3 hi, float3 p)
{
    /* The grid index: one multiply per axis by (res - 1) / (hi - lo), which
     * a loop over samples computes once (the lookups of a ray: 5 % of the
     * shadow render against a division per axis and sample). */
    float3 q = (p - lo) * (convert_float3(res.xyz - 1) / (hi - lo));
    int3 i0 = clamp(convert_int3(floor(q)), (int3)(0), res.xyz - 2);
    float3 f = clamp(q - convert_float3(i0), 0.0f, 1.0f);
    /* One 64-bit base, 32-bit offsets within the cell (as sample_volume). */
    int L = res.x, LW = res.x * res.y;
    __global const float *b = grid + ((size_t)i0.z * (size_t)LW + (size_t)(i0.x + L * i0.y));
    float c00 = LERP(b[0], b[1], f.x);
    float c10 = LERP(b[L], b[L + 1], f.x);
    float c01 = LERP(b[LW], b[LW + 1], f.x);
    float c11 = LERP(b[LW + L], b[LW + L + 1], f.x);
    return LERP(LERP(c00, c10, f.y), LERP(c01, c11, f.y), f.z);
}

/* The gradient (MODEL.md 5): numpy.gradient with the spacing at the held
 * vertices (central differences, one-sided first order at the held block's
 * ends: the global bounds, or ghost vertices that no owned sample's cell
 * has as a corner), interpolated trilinearly.  A vertex's difference is
 * taken from the volume where a sample needs it, with the arithmetic a
 * gradient volume computed once per vertex would use (the same bits), so
 * phong holds no gradient volume (16 bytes a vertex, 4x the volume) and its
 * build computes none.  `central`: the vertex has neighbours on both sides
 * along the axis (then up and down are they, else the vertex itself and its
 * one neighbour); s the spacing along the axis. */
inline float vertex_diff(float up, float down, int central, float s)
{
    return (up - down) / (central ? 2.0f * s : s);
}

/* Corner cc (x fastest) of the cell at held (ix, iy, iz), flat index o:
 * its vertex's gradient, one corner at a time (gradient_at's NaN rule). */
inline float3 corner_gradient(__global const float *vol, const volume_t *v, float3 sp, int ix,
                              int iy, int iz, size_t o, int cc)
{
    int p[3] = {ix + (cc & 1), iy + ((cc >> 1) & 1), iz + (cc >> 2)};
    int n[3] = {v->dim.x, v->dim.y, v->dim.z};
    size_t st[3] = {1, (size_t)v->dim.x, (size_t)v->dim.x * (size_t)v->dim.y};
    float s[3] = {sp.x, sp.y, sp.z}, g[3];
    for (int a = 0; a < 3; ++a) {
        int lo = p[a] > 0, hi = p[a] < n[a] - 1;
        g[a] = vertex_diff(vol[o + (hi ? st[a] : 0)], vol[o - (lo ? st[a] : 0)], lo && hi, s[a]);
    }
    return (float3)(g[0], g[1], g[2]);
}

/* The 32 vertices the eight corners' differences read, gathered once each
 * (gradient_at and span_gradient load them, each with its own index width):
 * the corners c (x fastest), and per corner one outer neighbour along each
 * axis, ox oy oz (the corner itself where the held block ends there).  The
 * cell's low corners have a neighbour below them if `*l`, its high ones one
 * above them if `*h`. */
typedef struct {
    float c[8], ox[8], oy[8], oz[8];
    int xl, xh, yl, yh, zl, zh;
} cell_vertices_t;

inline cell_vertices_t cell_flags(const volume_t *v, int ix, int iy, int iz)
{
    cell_vertices_t cv;
    cv.xl = ix > 0; cv.xh = ix + 1 < v->dim.x - 1;
    cv.yl = iy > 0; cv.yh = iy + 1 < v->dim.y - 1;
    cv.zl = iz > 0; cv.zh = iz + 1 < v->dim.z - 1;
    return cv;
}

/* Corner cc's outer neighbours' offsets from it, per axis (signed: below a
 * low corner, above a high one; 0 where the block ends). */
#define OUTER_X(CV_, CC_) ((CC_) & 1 ? ((CV_).xh ? 1 : 0) : -((CV_).xl ? 1 : 0))
#define OUTER_Y(CV_, CC_, SY_) (((CC_) >> 1) & 1 ? ((CV_).yh ? (SY_) : 0) : -((CV_).yl ? (SY_) : 0))
#define OUTER_Z(CV_, CC_, SZ_) ((CC_) >> 2 ? ((CV_).zh ? (SZ_) : 0) : -((CV_).zl ? (SZ_) : 0))

/* The trilinear sum of the corners' gradients at fractions (fx, fy, fz),
 * corners in order, from the loaded vertices (the same arithmetic whoever
 * loaded them: the same bits). */
inline float3 cell_gradient(const cell_vertices_t *cv, float fx, float fy, float fz, float3 sp)
{
    float x = 0.0f, y = 0.0f, z = 0.0f;
#pragma unroll
    for (int cc = 0; cc < 8; ++cc) {
        int dx = cc & 1, dy = (cc >> 1) & 1, dz = cc >> 2;
        float w = (dx ? fx : 1.0f - fx) * (dy ? fy : 1.0f - fy) * (dz ? fz : 1.0f - fz);
        float gxc = dx ? vertex_diff(cv->ox[cc], cv->c[cc - 1], cv->xh, sp.x)
                       : vertex_diff(cv->c[cc + 1], cv->ox[cc], cv->xl, sp.x);
        float gyc = dy ? vertex_diff(cv->oy[cc], cv->c[cc - 2], cv->yh, sp.y)
                       : vertex_diff(cv->c[cc + 2], cv->oy[cc], cv->yl, sp.y);
        float gzc = dz ? vertex_diff(cv->oz[cc], cv->c[cc - 4], cv->zh, sp.z)
                       : vertex_diff(cv->c[cc + 4], cv->oz[cc], cv->zl, sp.z);
        x += w * gxc;
        y += w * gyc;
        z += w * gzc;
    }
    return (float3)(x, y, z);
}

/* The trilinear gradient at the cell's point: zero weights skipped, so a
 * non-finite gradient with weight 0 never enters.  Summed first without
 * branches, all eight corners in the same order (a zero weight adds +-0 to a
 * sum that is never -0: the same bits); only a NaN result, which a
 * non-finite corner may cause, takes the corner-by-corner rule.  64-bit
 * indices (any block). */
inline float3 gradient_at(__global const float *vol, const volume_t *v, float3 sp,
                          const cell_t *cell)
{
    cell_vertices_t cv = cell_flags(v, cell->ix, cell->iy, cell->iz);
    long sy = (long)cell->sy, sz = (long)cell->sz;
#pragma unroll
    for (int cc = 0; cc < 8; ++cc) {
        size_t o = corner_index(cell, cc);
        cv.c[cc] = vol[o];
        cv.ox[cc] = vol[(long)o + OUTER_X(cv, cc)];
        cv.oy[cc] = vol[(long)o + OUTER_Y(cv, cc, sy)];
        cv.oz[cc] = vol[(long)o + OUTER_Z(cv, cc, sz)];
    }
    float3 n = cell_gradient(&cv, cell->f.x, cell->f.y, cell->f.z, sp);
    if (!(isnan(n.x) || isnan(n.y) || isnan(n.z))) return n;
    n = (float3)(0.0f);
    for (int cc = 0; cc < 8; ++cc) {
        float wgt = corner_weight(cell, cc);
        if (wgt != 0.0f)
            n += wgt * corner_gradient(vol, v, sp, cell->ix, cell->iy, cell->iz,
                                       corner_index(cell, cc), cc);
    }
    return n;
}

/* gradient_at's sum for a span's sample at global index (gx, gy, gz), over
 * scalars: the same cell (span_cell's), vertices and arithmetic with 32-bit
 * indices; NaN where that sum is NaN (the caller then takes gradient_at
 * itself).  `corners`: the cell's eight values already loaded (corner cc
 * at corners[cc * cstride], the sample's own fetch: render_lanes), or 0 to
 * load them here with the rest. */
inline void span_gradient_with(__global const float *vol, const volume_t *v, float3 sp,
                               float gx, float gy, float gz, const float *corners, int cstride,
                               float *nx, float *ny, float *nz)
{
    float lx = gx - (float)v->off.x, ly = gy - (float)v->off.y, lz = gz - (float)v->off.z;
    int ix = clamp((int)floor(lx), 0, max(v->dim.x - 2, 0));
    int iy = clamp((int)floor(ly), 0, max(v->dim.y - 2, 0));
    int iz = clamp((int)floor(lz), 0, max(v->dim.z - 2, 0));
    float fx = clamp(lx - (float)ix, 0.0f, 1.0f);
    float fy = clamp(ly - (float)iy, 0.0f, 1.0f);
    float fz = clamp(lz - (float)iz, 0.0f, 1.0f);
    int sy = v->dim.x, sz = v->dim.x * v->dim.y;
    int b = iz * sz + (ix + sy * iy);
    cell_vertices_t cv = cell_flags(v, ix, iy, iz);
#pragma unroll
    for (int cc = 0; cc < 8; ++cc) {
        int o = b + (cc & 1) + ((cc >> 1) & 1) * sy + (cc >> 2) * sz;
        cv.c[cc] = corners ? corners[cc * cstride] : vol[o];
        cv.ox[cc] = vol[o + OUTER_X(cv, cc)];
        cv.oy[cc] = vol[o + OUTER_Y(cv, cc, sy)];
        cv.oz[cc] = vol[o + OUTER_Z(cv, cc, sz)];
    }
    float3 n = cell_gradient(&cv, fx, fy, fz, sp);
    *nx = n.x; *ny = n.y; *nz = n.z;
}

inline void span_gradient(__global const float *vol, const volume_t *v, float3 sp, float gx,
                          float gy, float gz, float *nx, float *ny, float *nz)
{
    span_gradient_with(vol, v, sp, gx, gy, gz, 0, 0, nx, ny, nz);
}

/* span_gradient_with for the lanes' samples at index g, on the cell corners
 * their fetch loaded (sample_volume_lanes_at): lane q's sum in nx[q],
 * ny[q], nz[q] (NaN where gradient_at's rule is needed); the lanes of `on`
 * are the ones whose sums are used.  Where every lane's cell is inside the
 * block (every vertex difference central: the lanes not in `on` moved to
 * cell (1, 1, 1)), the 24 outer neighbours are read at fixed offsets from
 * the lanes' cell bases and the sums made in lanes, the arithmetic of
 * cell_gradient with its flags all set (the same bits); elsewhere
 * span_gradient_with in a loop over the lanes that the compiler
 * vectorises, whose per-lane offsets it turned into an address extraction
 * for every load (phong 1.13-1.23x with the fast path, docs/performance.md
 * 2).  render.cl phong_lanes, and its reads ceiling (bench.cl fetch_lanes,
 * READS 2). */
inline void gradient_lanes(__global const float *vol, const volume_t *v, float3 sp, lanes3_t g,
                           const floatL *corners, intL on, float *nx, float *ny, float *nz)
{
    intL ix, iy, iz;
    floatL fx, fy, fz;
    cell_lanes(v, g, &ix, &iy, &iz, &fx, &fy, &fz);   /* the fetch's cells */
    intL one = (intL)(1);
    ix = select(ix, one, ~on); iy = select(iy, one, ~on); iz = select(iz, one, ~on);
    if (lanes_all((ix > 0) & (ix + 1 < v->dim.x - 1) & (iy > 0) & (iy + 1 < v->dim.y - 1)
                  & (iz > 0) & (iz + 1 < v->dim.z - 1))) {   /* cell_flags all set */
        int sy = v->dim.x, sz = v->dim.x * v->dim.y;
        cells_lanes_t c = cells_lanes(vol, ix + sy * iy, iz, sz);
        /* The 24 outer neighbours: per row of the cell (dy, dz) its x - 1
         * and x + 2 (cells_row_ends), and the rows beyond in y and in z
         * by pairs (cells_pair). */
        floatL OX[8], OY[8], OZ[8];
#pragma unroll
        for (int r = 0; r < 4; ++r) {
            int dy = r & 1, dz = r >> 1, o = dy * sy + dz * sz;
            cells_row_ends(&c, o - 1, &OX[2 * r], &OX[2 * r + 1]);
            cells_pair(&c, dz * sz + (dy ? 2 * sy : -sy), &OY[2 * r], &OY[2 * r + 1]);
            cells_pair(&c, dy * sy + (dz ? 2 * sz : -sz), &OZ[2 * r], &OZ[2 * r + 1]);
        }
        floatL x = 0.0f, y = 0.0f, z = 0.0f;
#pragma unroll
        for (int cc = 0; cc < 8; ++cc) {         /* cell_gradient, vertex_diff central */
            int dx = cc & 1, dy = (cc >> 1) & 1, dz = cc >> 2;
            floatL w = (dx ? fx : 1.0f - fx) * (dy ? fy : 1.0f - fy) * (dz ? fz : 1.0f - fz);
            floatL ox = OX[cc], oy = OY[cc], oz = OZ[cc];
            floatL gxc = dx ? (ox - corners[cc - 1]) / (2.0f * sp.x)
                            : (corners[cc + 1] - ox) / (2.0f * sp.x);
            floatL gyc = dy ? (oy - corners[cc - 2]) / (2.0f * sp.y)
                            : (corners[cc + 2] - oy) / (2.0f * sp.y);
            floatL gzc = dz ? (oz - corners[cc - 4]) / (2.0f * sp.z)
                            : (corners[cc + 4] - oz) / (2.0f * sp.z);
            x += w * gxc;
            y += w * gyc;
            z += w * gzc;
        }
        lanes_store(x, nx); lanes_store(y, ny); lanes_store(z, nz);
        return;
    }
    float gq[3][LANES_W], c8[8][LANES_W];
    lanes_store(g.x, gq[0]); lanes_store(g.y, gq[1]); lanes_store(g.z, gq[2]);
#pragma unroll
    for (int cc = 0; cc < 8; ++cc) lanes_store(corners[cc], c8[cc]);
#pragma clang loop unroll(disable) vectorize(enable)
    for (int q = 0; q < LANES_W; ++q)            /* vectorised */
        span_gradient_with(vol, v, sp, gq[0][q], gq[1][q], gq[2][q], &c8[0][q], LANES_W, &nx[q],
                           &ny[q], &nz[q]);
}

#endif
