/* Test-only probes of miniapp/cl/common.h: each inline function behind a tiny
 * kernel, one work item per case, so tests/test_numerics.py can hold it
 * against float64 numpy.  Built with common.h inlined, as Device.kernel does.
 * Points and directions are packed as 3 floats (vload3). */
#include "common.h"

#define VOLUME_ARGS \
    __global const float *vol, int4 dim, int4 off, int4 own_lo, int4 own_hi, \
    int4 closed, float4 origin, float4 inv_spacing
#define MAKE_VOLUME(v) \
    volume_t v = {dim, off, own_lo, own_hi, closed, origin, inv_spacing}

/* a'(a, r) as the render kernel forms it: tau, then -expm1(-tau). */
__kernel void p_opacity(__global const float *a, __global const float *r,
                        __global float *tau, __global float *ap)
{
    int i = get_global_id(0);
    float t = optical_depth(a[i], r[i]);
    tau[i] = t;
    ap[i] = -expm1(-t);
}

/* Transmittance after n equal samples: Kahan sum of optical depths, exp(-),
 * and the accumulated opacity -expm1(-tau) as render.cl writes it.  ert != 0
 * stops as the kernels do (once tau > ERT_TAU); used = samples taken. */
__kernel void p_accumulate(__global const float *a, __global const float *r,
                           __global const int *n, int ert, __global float *tau_out,
                           __global float *T, __global float *A, __global int *used)
{
    int i = get_global_id(0);
    float tau = 0.0f, comp = 0.0f;
    float x = optical_depth(a[i], r[i]);
    int k = 0;
    for (; k < n[i]; ++k) {
        kahan_add(&tau, &comp, x);
        if (ert && tau > ERT_TAU) { ++k; break; }
    }
    tau_out[i] = tau;
    T[i] = exp(-tau);
    A[i] = -expm1(-tau);
    used[i] = k;
}

/* The same with a sequence of opacities per case (row i of a m-wide table). */
__kernel void p_accumulate_seq(__global const float *a, int m, float r,
                               __global float *tau_out, __global float *T)
{
    int i = get_global_id(0);
    float tau = 0.0f, comp = 0.0f;
    for (int k = 0; k < m; ++k)
        kahan_add(&tau, &comp, optical_depth(a[i * m + k], r));
    tau_out[i] = tau;
    T[i] = exp(-tau);
}

__kernel void p_clip(__global const float *o, __global const float *d,
                     float4 lo, float4 hi, __global int *hit,
                     __global float *t0, __global float *t1)
{
    int i = get_global_id(0);
    float a = NAN, b = NAN;
    hit[i] = clip_ray(vload3(i, o), vload3(i, d), lo.xyz, hi.xyz, &a, &b);
    t0[i] = a;
    t1[i] = b;
}

/* Ownership of global index positions g, on rays of direction d, by one block. */
__kernel void p_owns(VOLUME_ARGS, __global const float *g, __global const float *d,
                     __global int *out)
{
    int i = get_global_id(0);
    MAKE_VOLUME(v);
    out[i] = owns(&v, vload3(i, g), vload3(i, d));
}

/* The view samples of the render kernel, p = o + (k step) dir, g as it
 * computes them, for rays (o, d) and k = 0 .. K-1 (row-major i * K + k). */
__kernel void p_view_samples(__global const float *o, __global const float *d,
                             float step, int K, float4 origin, float4 inv_spacing,
                             __global float *g)
{
    int i = get_global_id(0), k = get_global_id(1);
    volume_t v = {(int4)(0), (int4)(0), (int4)(0), (int4)(0), (int4)(0), origin, inv_spacing};
    float3 p = vload3(i, o) + ((float)k * step) * vload3(i, d);
    vstore3(world_to_index(&v, p), i * K + k, g);
}

__kernel void p_sample(VOLUME_ARGS, __global const float *g, __global float *out)
{
    int i = get_global_id(0);
    MAKE_VOLUME(v);
    out[i] = sample_volume(vol, &v, vload3(i, g));
}

__kernel void p_tf(__constant const float *pts, float smin, float inv_srange, int n,
                   __global const float *s, __global float4 *out)
{
    int i = get_global_id(0);
    tf_t tf = {smin, inv_srange, n, 0.0f};
    out[i] = tf_lookup(pts, &tf, s[i]);
}

/* exp(-light_depth) from a light to points x through the owned domain. */
__kernel void p_light(VOLUME_ARGS, __constant const float *pts, float smin,
                      float inv_srange, int n, float4 light, float step, float r,
                      __global const float *x, __global float *T)
{
    int i = get_global_id(0);
    MAKE_VOLUME(v);
    tf_t tf = {smin, inv_srange, n, 0.0f};
    T[i] = exp(-light_depth(vol, &v, pts, &tf, light.xyz, vload3(i, x), step, r));
}
