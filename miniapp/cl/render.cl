/* Ray casting of one block into its partial image (paper 3.3.1, MODEL.md 3
 * and 5).  SHADING is fixed at build time: 0 none, 1 shadow, 2 exact, 3 phong.
 * One work item per pixel of the block's screen rectangle. */
#include "common.h"

#ifndef SHADING
#define SHADING 0
#endif

#define VOLUME_ARGS \
    __global const float *vol, int4 dim, int4 off, int4 own_lo, int4 own_hi, \
    int4 closed, float4 origin, float4 inv_spacing
#define MAKE_VOLUME(v) \
    volume_t v = {dim, off, own_lo, own_hi, closed, origin, inv_spacing}

__kernel void render(
    VOLUME_ARGS,
    __constant const float *tf_pts, float tf_smin, float tf_inv_srange, int tf_n,
    float4 eye, float4 forward, float4 right, float4 true_up,
    float tan_x, float tan_y, int width, int height,
    int rect_x, int rect_y, int rect_w, int rect_h,
    float step, float r_view, float ambient,
    /* shadow: the rank's shadow grid over its domain */
    __global const float *shadow, int4 sres, float4 slo, float4 shi,
    /* exact and phong: the light */
    float4 light, float light_step, float r_light,
    /* exact: the whole volume, for the light march */
    __global const float *whole, int4 wdim,
    /* empty-space skipping: macrocell occupancy of the held and the whole volume */
    __global const uchar *occ, int4 mdim, __global const uchar *wocc, int4 wmdim,
    /* phong: gradient at the vertices held, and the coefficients */
    __global const float4 *grad, float diffuse, float specular, float shininess,
    __global float4 *out)
{
    int px = get_global_id(0), py = get_global_id(1);
    if (px >= rect_w || py >= rect_h) return;
    int i = rect_x + px, j = rect_y + py;
    MAKE_VOLUME(v);
    tf_t tf = {tf_smin, tf_inv_srange, tf_n, 0.0f};

    /* MODEL.md 3: the ray of pixel (i, j). */
    float xn = (2.0f * ((float)i + 0.5f) / (float)width - 1.0f) * tan_x;
    float yn = (1.0f - 2.0f * ((float)j + 0.5f) / (float)height) * tan_y;
    float3 dir = normalize(forward.xyz + xn * right.xyz + yn * true_up.xyz);
    float3 o = eye.xyz;

    float3 lo, hi, sp = 1.0f / inv_spacing.xyz;
    owned_box(&v, &lo, &hi);
    float4 result = (float4)(0.0f);
    float t0, t1;
    if (clip_ray(o, dir, lo - 0.5f * sp, hi + 0.5f * sp, &t0, &t1) && t1 >= 0.0f) {
        int k0 = max(0, (int)floor(t0 / step) - 1);
        int k1 = (int)ceil(t1 / step) + 1;
#if SHADING == 2
        volume_t w = {wdim, (int4)(0), (int4)(0), wdim - 1, (int4)(1), origin, inv_spacing};
        skip_t wsk = {wocc, wmdim};
#endif
        skip_t sk = {occ, mdim};
        float tau = 0.0f, comp = 0.0f;      /* optical depth in front of the sample */
        float3 C = (float3)(0.0f);
        for (int k = k0, next = k0; k <= k1; k = next) {
            next = k + 1;
            float3 p = o + ((float)k * step) * dir;
            float3 g = world_to_index(&v, p);
            if (!owns(&v, g, dir)) continue;
            float4 c = tf_lookup(tf_pts, &tf, sample_volume(vol, &v, g));
            if (!(c.w > 0.0f)) {                 /* transparent: no shading work, */
                next = skip_empty(&sk, &v, g, o, dir, step, k);   /* and skip empty space */
                continue;
            }
            float3 rgb = c.xyz;
#if SHADING == 1
            float T = shadow_lookup(shadow, sres, slo.xyz, shi.xyz, p);
            rgb *= ambient + (1.0f - ambient) * T;
#elif SHADING == 2
            float T = exp(-light_depth_skip(whole, &w, &wsk, tf_pts, &tf, light.xyz, p,
                                            light_step, r_light));
            rgb *= ambient + (1.0f - ambient) * T;
#elif SHADING == 3
            /* Trilinear gradient (MODEL.md 5), VTK's two-sided Blinn-Phong. */
            cell_t cell = cell_at(&v, g);
            float3 n = (float3)(0.0f);
            for (int cc = 0; cc < 8; ++cc) {
                float wgt = corner_weight(&cell, cc);
                if (wgt != 0.0f) n += wgt * grad[corner_index(&cell, cc)].xyz;
            }
            float nl = length(n);
            if (nl > 0.0f && isfinite(nl)) {
                n /= nl;
                float3 lv = normalize(light.xyz - p);
                float3 vv = -dir;
                float3 h = normalize(lv + vv);
                float spec = specular * pow(fabs(dot(n, h)), shininess);
                rgb = rgb * (ambient + diffuse * fabs(dot(n, lv))) + spec;
            } else {
                rgb *= ambient;
            }
#endif
            float tk = optical_depth(c.w, r_view);
            float ak = -expm1(-tk);                  /* a'_k, MODEL.md 2 */
            C += exp(-tau) * ak * rgb;               /* (1 - A) a'_k c_k, MODEL.md 3 */
            kahan_add(&tau, &comp, tk);
            if (tau > ERT_TAU) break;
        }
        result = (float4)(C, -expm1(-tau));
    }
    out[py * rect_w + px] = result;
}

/* Gradient at every held vertex (MODEL.md 5, numpy.gradient with the
 * spacing): central differences inside, one-sided first order at the global
 * bounds.  Ghost vertices on a block's outer edge get a one-sided difference
 * too, but trilinear sampling inside the owned domain never reads them. */
__kernel void vertex_gradient(__global const float *vol, int4 dim, float4 spacing,
                              __global float4 *grad)
{
    int x = get_global_id(0), y = get_global_id(1), z = get_global_id(2);
    if (x >= dim.x || y >= dim.y || z >= dim.z) return;
    size_t sy = (size_t)dim.x, sz = (size_t)dim.x * (size_t)dim.y;
    size_t c = (size_t)x + sy * (size_t)y + sz * (size_t)z;
    int p[3] = {x, y, z}, n[3] = {dim.x, dim.y, dim.z};
    size_t st[3] = {1, sy, sz};
    float s[3] = {spacing.x, spacing.y, spacing.z};
    float gv[3];
    for (int a = 0; a < 3; ++a) {
        int has_lo = p[a] > 0, has_hi = p[a] < n[a] - 1;
        if (has_lo && has_hi)
            gv[a] = (vol[c + st[a]] - vol[c - st[a]]) / (2.0f * s[a]);
        else if (has_hi)
            gv[a] = (vol[c + st[a]] - vol[c]) / s[a];
        else if (has_lo)
            gv[a] = (vol[c] - vol[c - st[a]]) / s[a];
        else
            gv[a] = 0.0f;
    }
    grad[c] = (float4)(gv[0], gv[1], gv[2], 0.0f);
}
