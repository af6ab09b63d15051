/* Local shadow volume generation, the "sweep" method (issue 8, beyond the
 * paper): the transmittance propagates through this rank's shadow grid away
 * from the light, level by level, each vertex reading vertices of earlier
 * levels only.  Same quantity as shadow_local.cl (MODEL.md 6: the light
 * transmittance at each vertex through this rank's own domain), so the face
 * exchange and the global phase take it unchanged.
 *
 * For vertex x, step back along the light ray towards the light to the grid
 * plane SWEEP_SPAN indices back on the ray's dominant axis (the one it
 * crosses most planes of per unit length): the crossing point q lies in that
 * plane, between four vertices that are SWEEP_SPAN indices closer to the
 * light on that axis and no farther on the others; T(x) = T(q) exp(-tau(q ->
 * x)), T(q) bilinear in the plane, tau(q -> x) sampled along the segment.
 * Where the ray leaves the grid before that plane, T(q) = 1 at the exit.
 * Cost: a few samples per vertex, not a whole light ray; SWEEP_SPAN trades
 * samples for fewer interpolations along a ray (each smooths the shadow a
 * little: docs/performance.md measures it).
 *
 * Order: level(v) = sum over axes of ceil(|v_a - l_a|), l the light's
 * fractional grid index (shadow/local.py); the four vertices read have a
 * level at least SWEEP_SPAN lower (SWEEP_SPAN lower on the dominant axis, no
 * higher on the others), so SWEEP_SPAN consecutive levels run in one launch,
 * the launches in order; this launch's levels start at `first`.  Where
 * the light lies inside the cell (the segment light -> x crosses no grid
 * plane), or a face vertex is not of a lower level (float rounding at the
 * light's own planes), the vertex is marched directly (light_depth_skip,
 * shadow_local's arithmetic), and so is a vertex whose ray runs in a plane of
 * the grid's bounding faces (whose samples the domain may not own), or one
 * that would read such a vertex (a light exactly on a block's face: the
 * local T is discontinuous there).
 *
 * level_axes holds each axis' terms (shadow/local.py sweep_level_axes: x's
 * res.x, then y's, then z's), summed here for a face vertex's level.
 * Vertices are processed through `order` (flat indices sorted by level):
 * this launch takes order[start .. start + count), of levels >= first.
 * One light per launch sequence (its grid at transmittance + grid_offset):
 * a point light, or a directional light, whose rays start on its plane
 * (light_ray) and whose levels count from the faces it meets first. */
#include "common.h"

#ifndef SWEEP_SPAN
#define SWEEP_SPAN 2
#endif
#ifndef SEGMENT_SPAN
#define SEGMENT_SPAN 8
#endif

/* Grid coordinate of index n on an axis of `res` vertices over [lo, hi],
 * as shadow_vertex forms it (exact at both ends). */
inline float grid_coord(float lo, float hi, int n, int res)
{
    if (n == res - 1) return hi;
    return mix(lo, hi, (float)n / (float)(res - 1));
}

/* Optical depth of the segment x - t dir, t in [0, len]: n = ceil(len /
 * step) samples at the midpoints of n equal parts, each part's opacity
 * corrected for its length (MODEL.md 2). */
inline float segment_depth(__global const float *vol, const volume_t *v,
                           __constant const float *pts, const tf_t *tf,
                           float3 x, float3 dir, float len, float step, float unit)
{
    int n = max(1, (int)ceil(len / step));
    float h = len / (float)n;
    float r = h / unit;
    float tau = 0.0f, comp = 0.0f;
    int m = 0;
#if defined(SPAN_DEPTH) && (defined(TF_TABLE) || defined(TF_POINTS))
    /* SEGMENT_SPAN samples at a time in a loop over scalars the compiler
     * vectorises (a CPU device, kernels.py span_defines; as ray_depth): the
     * same positions, values and depths, summed in order, one by one, so
     * the sum is the one-sample loop's to the bit. */
    SPAN_TF_POINTS(P, pts);
    for (; m < n; m += SEGMENT_SPAN) {
        float val[SEGMENT_SPAN], a[SEGMENT_SPAN];
        int nan_any = 0;
        for (int q = 0; q < SEGMENT_SPAN; ++q) {     /* vectorised */
            float t = ((float)min(m + q, n - 1) + 0.5f) * h;
            float gx = (x.x - t * dir.x - v->origin.x) * v->inv_spacing.x;
            float gy = (x.y - t * dir.y - v->origin.y) * v->inv_spacing.y;
            float gz = (x.z - t * dir.z - v->origin.z) * v->inv_spacing.z;
            float s = span_sample(vol, v, gx, gy, gz);
            val[q] = s;
            nan_any |= isnan(s);
        }
        for (int q = 0; q < SEGMENT_SPAN; ++q)   /* vectorised; apart: render_spans' reason */
            a[q] = span_light_w(pts, P, tf, val[q]);
        int e = min(SEGMENT_SPAN, n - m);
        if (nan_any)                             /* rare: the exact rule (sample_volume) */
            for (int q = 0; q < e; ++q)
                if (isnan(val[q]))
                    a[q] = tf_sample(pts, tf, sample_volume(vol, v, world_to_index(
                               v, x - (((float)(m + q) + 0.5f) * h) * dir))).w;
        for (int q = 0; q < e; ++q)
            if (a[q] > 0.0f) kahan_add(&tau, &comp, sample_depth(a[q], r));
    }
#elif defined(TF_TABLE)
    /* Four samples at a time in float4 lanes (common.h "four rays"): the
     * same positions, values and depths; summed in order, one by one, so
     * the sum is the one-sample loop's to the bit. */
    for (; m + 4 <= n; m += 4) {
        float4 t = ((float4)((float)m, (float)(m + 1), (float)(m + 2), (float)(m + 3)) + 0.5f) * h;
        lanes3_t p = {x.x - t * dir.x, x.y - t * dir.y, x.z - t * dir.z};
        lanes3_t rgb;
        float4 a;
        tf_table_at4(pts, tf, sample_volume4(vol, v, lanes_index(v, p)), &rgb, &a);
        float4 d = a * r;                        /* sample_depth */
        if (a.x > 0.0f) kahan_add(&tau, &comp, d.x);
        if (a.y > 0.0f) kahan_add(&tau, &comp, d.y);
        if (a.z > 0.0f) kahan_add(&tau, &comp, d.z);
        if (a.w > 0.0f) kahan_add(&tau, &comp, d.w);
    }
#endif
    for (; m < n; ++m) {
        float3 p = x - (((float)m + 0.5f) * h) * dir;
        float a = tf_sample(pts, tf, sample_volume(vol, v, world_to_index(v, p))).w;
        if (a > 0.0f) kahan_add(&tau, &comp, sample_depth(a, r));
    }
    return tau;
}

__kernel void sweep_level(
    __global const float *vol, volume_t v,
    __constant const float *tf_pts, tf_t tf,
    __global const uchar *occ, int4 mdim,
    light_t light, grid_t grid,
    __global const int *order, __global const int *level_axes, int start, int count, int first,
    int grid_offset, __global float *transmittance)
{
    int w = get_global_id(0);
    if (w >= count) return;
    transmittance += grid_offset;             /* this light's grid */
    int idx = order[start + w];
    int4 res = grid.res;
    int i = idx % res.x, j = (idx / res.x) % res.y, k = idx / (res.x * res.y);
    float3 x = shadow_vertex(&grid, i, j, k);
    /* The light ray to x (cl/common.h light_ray): from a point light, or from
     * a directional light's start plane; lp is where it starts. */
    float3 lp, dir;
    float dist;
    if (!light_ray(&light, x, &lp, &dir, &dist)) { transmittance[idx] = 1.0f; return; }

    int id[3] = {i, j, k}, rr[3] = {res.x, res.y, res.z};
    float xx[3] = {x.x, x.y, x.z}, dd[3] = {dir.x, dir.y, dir.z};
    float ll[3] = {grid.lo.x, grid.lo.y, grid.lo.z}, hh[3] = {grid.hi.x, grid.hi.y, grid.hi.z};
    float lpp[3] = {lp.x, lp.y, lp.z};
    /* Back along the ray: where it leaves the grid (texit), and the dominant
     * axis (most planes crossed per unit length). */
    float texit = INFINITY, best = 0.0f;
    int ax = -1;
    for (int a = 0; a < 3; ++a) {
        if (fabs(dd[a]) < FLT_MIN || rr[a] < 2) continue;
        float bound = dd[a] > 0.0f ? ll[a] : hh[a];
        texit = fmin(texit, (xx[a] - bound) / dd[a]);
        float rate = fabs(dd[a]) * (float)(rr[a] - 1) / (hh[a] - ll[a]);
        if (rate > best) { best = rate; ax = a; }
    }
    /* A ray in the plane of one of the grid's bounding faces (the light in
     * that plane too): whether the domain holds that plane's samples is
     * ownership's call (MODEL.md 3, cl/common.h owns): march it. */
    int in_face = 0;
    for (int a = 0; a < 3; ++a)
        in_face |= fabs(dd[a]) < FLT_MIN && (id[a] == 0 || id[a] == rr[a] - 1);
    float T = 1.0f;
    int direct = ax < 0 || in_face;
    if (!direct) {
        int sa = dd[ax] > 0.0f ? 1 : -1;
        int n = id[ax] - SWEEP_SPAN * sa;     /* the plane to step back to */
        float tp = (n < 0 || n >= rr[ax]) ? INFINITY
                 : (xx[ax] - grid_coord(ll[ax], hh[ax], n, rr[ax])) / dd[ax];
        if (!(fmin(tp, texit) < dist)) {
            direct = 1;                       /* the light is nearer than both */
        } else if (!(tp < texit)) {
            /* The ray leaves the grid first: nothing of this domain beyond,
             * but the light's own sample s_0 where it leaves at the light (a
             * light on the domain's boundary), if the domain owns it. */
            float tau = segment_depth(vol, &v, tf_pts, &tf, x, dir, fmax(texit, 0.0f), light.step,
                                      light.step / light.r);
            if (!(texit < dist * (1.0f - 1e-5f))) {
                float3 g0 = world_to_index(&v, lp);
                if (owns(&v, g0, dir)) {
                    float a0 = tf_sample(tf_pts, &tf, sample_volume(vol, &v, g0)).w;
                    if (a0 > 0.0f) tau += sample_depth(a0, light.r);
                }
            }
            T = exp(-tau);
        } else {
            float3 q = x - tp * dir;
            float qq[3] = {q.x, q.y, q.z};
            int base[3];
            float f[3];
            for (int b = 0; b < 3; ++b) {
                if (b == ax) { base[b] = n; f[b] = 0.0f; continue; }
                float g = (qq[b] - ll[b]) / (hh[b] - ll[b]) * (float)(rr[b] - 1);
                int n0 = clamp((int)floor(g), 0, max(rr[b] - 2, 0));
                base[b] = n0;
                f[b] = rr[b] < 2 ? 0.0f : clamp(g - (float)n0, 0.0f, 1.0f);
            }
            float acc = 0.0f;
            for (int c = 0; c < 8 && !direct; ++c) {
                int o[3] = {c & 1, (c >> 1) & 1, c >> 2};
                if (o[ax]) continue;
                float wgt = 1.0f;
                int vi[3];
                for (int b = 0; b < 3; ++b) {
                    vi[b] = base[b] + o[b];
                    if (b != ax) wgt *= o[b] ? f[b] : 1.0f - f[b];
                }
                if (wgt == 0.0f) continue;
                int m = vi[0] + res.x * (vi[1] + res.y * vi[2]);
                if (level_axes[vi[0]] + level_axes[res.x + vi[1]] + level_axes[res.x + res.y + vi[2]]
                    >= first) { direct = 1; break; }   /* not computed yet */
                /* A vertex whose ray runs in a bounding face holds only this
                 * domain's share of that ray (ownership): not this ray's T. */
                for (int b = 0; b < 3; ++b)
                    if ((vi[b] == 0 || vi[b] == rr[b] - 1)
                        && (light.directional ? fabs(dd[b]) < FLT_MIN
                                              : grid_coord(ll[b], hh[b], vi[b], rr[b]) == lpp[b]))
                        direct = 1;
                if (direct) break;
                acc += wgt * transmittance[m];
            }
            if (!direct)
                T = acc * exp(-segment_depth(vol, &v, tf_pts, &tf, x, dir, tp, light.step,
                                             light.step / light.r));
        }
    }
    if (direct) {
        skip_t sk = {occ, mdim};
        T = exp(-light_depth_skip(vol, &v, &sk, tf_pts, &tf, &light, x));
    }
    transmittance[idx] = T;
}
