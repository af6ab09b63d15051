/* Test-only probes of miniapp/cl/common.h: each inline function behind a tiny
 * kernel, one work item per case, so tests/test_numerics.py can hold it
 * against float64 numpy.  The probes call the same functions the kernels
 * call (ray_point, ray_acc_add, shadow_vertex, light_depth, ...) and take
 * the same structs (miniapp/kernels.py packs them), so a change to the real
 * code is what the tests see.  Built with common.h inlined, as Device.kernel
 * does.  Points and directions are packed as 3 floats (vload3). */
#include "common.h"

/* a'(a, r) as the render kernel forms it: tau, then -expm1(-tau). */
__kernel void p_opacity(__global const float *a, __global const float *r,
                        __global float *tau, __global float *ap)
{
    int i = get_global_id(0);
    float t = optical_depth(a[i], r[i]);
    tau[i] = t;
    ap[i] = -expm1(-t);
}

/* n equal samples of opacity a through the view-ray accumulation
 * (ray_acc_add, white colour): the optical depth, the transmittance, the
 * accumulated opacity as render.cl writes it, and the samples taken.  ert
 * != 0 stops where the render kernel stops (ray_acc_add's answer). */
__kernel void p_accumulate(__global const float *a, __global const float *r,
                           __global const int *n, int ert, __global float *tau_out,
                           __global float *T, __global float *A, __global int *used)
{
    int i = get_global_id(0);
    ray_acc_t acc = ray_acc_init();
    float x = optical_depth(a[i], r[i]);
    int k = 0;
    for (; k < n[i]; ++k) {
        if (ray_acc_add(&acc, x, (float3)(1.0f)) && ert) { ++k; break; }
    }
    tau_out[i] = acc.tau;
    T[i] = exp(-acc.tau);
    A[i] = ray_acc_result(&acc).w;
    used[i] = k;
}

/* The same with a sequence of opacities per case (row i of a m-wide table). */
__kernel void p_accumulate_seq(__global const float *a, int m, float r,
                               __global float *tau_out, __global float *T)
{
    int i = get_global_id(0);
    ray_acc_t acc = ray_acc_init();
    for (int k = 0; k < m; ++k)
        ray_acc_add(&acc, optical_depth(a[i * m + k], r), (float3)(1.0f));
    tau_out[i] = acc.tau;
    T[i] = exp(-acc.tau);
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
__kernel void p_owns(volume_t v, __global const float *g, __global const float *d,
                     __global int *out)
{
    int i = get_global_id(0);
    out[i] = owns(&v, vload3(i, g), vload3(i, d));
}

/* The view samples of the render kernel, ray_point then world_to_index, for
 * rays (o, d) and k = 0 .. K-1 (row-major i * K + k). */
__kernel void p_view_samples(__global const float *o, __global const float *d,
                             float step, int K, volume_t v, __global float *g)
{
    int i = get_global_id(0), k = get_global_id(1);
    vstore3(world_to_index(&v, ray_point(vload3(i, o), vload3(i, d), k, step)), i * K + k, g);
}

/* World positions of every vertex of a shadow grid (x fastest). */
__kernel void p_shadow_vertex(grid_t grid, __global float *x)
{
    int i = get_global_id(0), j = get_global_id(1), k = get_global_id(2);
    vstore3(shadow_vertex(&grid, i, j, k), i + grid.res.x * (j + grid.res.y * k), x);
}

__kernel void p_sample(__global const float *vol, volume_t v, __global const float *g,
                       __global float *out)
{
    int i = get_global_id(0);
    out[i] = sample_volume(vol, &v, vload3(i, g));
}

__kernel void p_tf(__constant const float *pts, tf_t tf, __global const float *s,
                   __global float4 *out)
{
    int i = get_global_id(0);
    out[i] = tf_lookup(pts, &tf, s[i]);
}

/* exp(-light_depth) from a light (point or directional) to points x
 * through the owned domain. */
__kernel void p_light(__global const float *vol, volume_t v, __constant const float *pts,
                      tf_t tf, light_t light, __global const float *x, __global float *T)
{
    int i = get_global_id(0);
    T[i] = exp(-light_depth(vol, &v, pts, &tf, &light, vload3(i, x)));
}

#ifdef TF_TABLE
/* The table path's view accumulation (transfer_function.table): n equal
 * samples of step opacity a' (view_step of a view-table sample), white: the
 * transmittance as a running product, the opacity render.cl writes, and the
 * samples taken; ert != 0 stops where the render kernel stops. */
__kernel void p_accumulate_table(__global const float *ap, __global const int *n, int ert,
                                 __global float *T, __global float *A, __global int *used)
{
    int i = get_global_id(0);
    ray_acc_t acc = ray_acc_init();
    int k = 0;
    for (; k < n[i]; ++k) {
        if (ray_acc_add(&acc, view_step(ap[i], 0.0f), (float3)(1.0f)) && ert) { ++k; break; }
    }
    T[i] = acc.T;
    A[i] = ray_acc_result(&acc).w;
    used[i] = k;
}
#endif

/* exp, expm1 and log1p as the kernels call them (common.h: its own forms on
 * a CPU target, the library's elsewhere). */
__kernel void p_math(__global const float *x, __global float *e, __global float *em1,
                     __global float *l1p)
{
    int i = get_global_id(0);
    e[i] = exp(x[i]);
    em1[i] = expm1(x[i]);
    l1p[i] = log1p(x[i]);
}

/* exp_neg and expm1_neg (common.h: exp and expm1 for x <= 0, as the
 * composite calls them). */
__kernel void p_math_neg(__global const float *x, __global float *e, __global float *em1)
{
    int i = get_global_id(0);
    e[i] = exp_neg(x[i]);
    em1[i] = expm1_neg(x[i]);
}

/* pown_squaring (common.h: the specular power for an integer shininess,
 * n a build constant in the kernels, the same operations). */
__kernel void p_pown(__global const float *x, int n, __global float *y)
{
    int i = get_global_id(0);
    y[i] = pown_squaring(x[i], n);
}
