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
 * Those three come from `runs` (one int4 per launch, made once per light)
 * at the launch's index b, which rides in its global work offset ((b + 1)
 * << run_shift, never 0, so PoCL compiles one variant): no kernel argument
 * is set per launch (pyopencl's set_arg costs 8 us here, three of them a
 * launch were a tenth of the sweep at 128^3).
 * One light per launch sequence (its grid at transmittance + grid_offset):
 * a point light, or a directional light, whose rays start on its plane
 * (light_ray) and whose levels count from the faces it meets first. */
#include "common.h"

#ifndef SWEEP_SPAN
#define SWEEP_SPAN 3
#endif
/* A segment's samples lie at most SWEEP_STEP light steps apart
 * (shadow.sweep_step): its n = ceil(len / (SWEEP_STEP light.step)) parts.
 * The sweep's error is its interpolation in the face planes, not the
 * segment's sampling (docs/performance.md 3 measures both). */
#ifndef SWEEP_STEP
#define SWEEP_STEP 3.0f
#endif

/* Optical depth of the segment x - t dir, t in [0, len]: n = ceil(len /
 * step) samples at the midpoints of n equal parts, each part's opacity
 * corrected for its length (MODEL.md 2).  sweep_level's; sweep_lanes (a
 * CPU device) takes the same samples of 16 segments side by side. */
inline float segment_depth(__global const float *vol, const volume_t *v,
                           __constant const float *pts, const tf_t *tf,
                           float3 x, float3 dir, float len, float step, float unit)
{
    int n = max(1, (int)ceil(len / step));
    float h = len / (float)n;
    float r = h / unit;
    float tau = 0.0f, comp = 0.0f;
    int m = 0;
#if defined(TF_TABLE)
    /* LANES_W samples at a time in lanes (common.h "rays in lanes"): the
     * same positions, values and depths; summed in order, one by one, so
     * the sum is the one-sample loop's to the bit. */
    for (; m + LANES_W <= n; m += LANES_W) {
        float tq[LANES_W], aq[LANES_W], dq[LANES_W];
        for (int q = 0; q < LANES_W; ++q) tq[q] = ((float)(m + q) + 0.5f) * h;
        floatL t = lanes_loadf(tq);
        lanes3_t p = {x.x - t * dir.x, x.y - t * dir.y, x.z - t * dir.z};
        lanes3_t rgb;
        floatL a;
        tf_table_at_lanes(pts, tf, sample_volume_lanes(vol, v, lanes_index(v, p)), &rgb, &a);
        lanes_store(a, aq);
        lanes_store(a * r, dq);                   /* sample_depth */
        for (int q = 0; q < LANES_W; ++q)
            if (aq[q] > 0.0f) kahan_add(&tau, &comp, dq[q]);
    }
#endif
    for (; m < n; ++m) {
        float3 p = x - (((float)m + 0.5f) * h) * dir;
        float a = tf_sample(pts, tf, sample_volume(vol, v, world_to_index(v, p))).w;
        if (a > 0.0f) kahan_add(&tau, &comp, sample_depth(a, r));
    }
    return tau;
}

/* 1 if the segment x - t dir, t in [0, len], lies outside the box [lo,
 * hi] (occupied_world_box): it is inside the grid, so inside the held
 * block, and every sample of it is transparent. */
inline int segment_clear(float3 lo, float3 hi, float3 x, float3 dir, float len)
{
    return segment_outside(lo, hi, x, x - len * dir);
}

/* What vertex idx of this launch needs (sweep_level, sweep_lanes):
 * SWEEP_ONE, T = 1 (no light ray: the vertex is the light, or not past a
 * directional light's plane); SWEEP_DIRECT, marched directly
 * (light_depth_skip from x); SWEEP_EXIT, the ray leaves the grid before the
 * plane: T = exp(-(tau + *extra)) over the segment x - t dir, t in [0,
 * *len], *extra the light's own sample's depth where *has_extra (a light on
 * the domain's boundary that the domain owns); SWEEP_FACE, T = T(q) exp(-tau)
 * over the segment back to the plane, T(q) bilinear in it: sum_c cw[c]
 * T[cm[c]] over the *nc face vertices, in order (sweep_face).  The face
 * vertices' T are read by the caller, after the set-up: in sweep_lanes,
 * read within each lane's set-up, they were a fifth of the kernel's time
 * (perf), waited on one lane at a time; all lanes' reads together overlap. */
#define SWEEP_ONE 0
#define SWEEP_DIRECT 1
#define SWEEP_EXIT 2
#define SWEEP_FACE 3
inline int sweep_setup(__global const float *vol, const volume_t *v,
                       __constant const float *tf_pts, const tf_t *tf, const light_t *light,
                       const grid_t *grid, __global const int *level_axes, int first, int idx,
                       float3 *x_out, float3 *dir_out, float *len, int *cm, float *cw, int *nc,
                       int *has_extra, float *extra)
{
    int4 res = grid->res;
    int i = idx % res.x, j = (idx / res.x) % res.y, k = idx / (res.x * res.y);
    float3 x = shadow_vertex(grid, i, j, k);
    *x_out = x;
    *has_extra = 0;
    /* The light ray to x (cl/common.h light_ray): from a point light, or from
     * a directional light's start plane; lp is where it starts. */
    float3 lp, dir;
    float dist;
    if (!light_ray(light, x, &lp, &dir, &dist)) return SWEEP_ONE;
    *dir_out = dir;

    int id[3] = {i, j, k}, rr[3] = {res.x, res.y, res.z};
    float xx[3] = {x.x, x.y, x.z}, dd[3] = {dir.x, dir.y, dir.z};
    float ll[3] = {grid->lo.x, grid->lo.y, grid->lo.z}, hh[3] = {grid->hi.x, grid->hi.y, grid->hi.z};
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
    if (ax < 0 || in_face) return SWEEP_DIRECT;
    int sa = dd[ax] > 0.0f ? 1 : -1;
    int n = id[ax] - SWEEP_SPAN * sa;         /* the plane to step back to */
    float tp = (n < 0 || n >= rr[ax]) ? INFINITY
             : (xx[ax] - grid_coord(ll[ax], hh[ax], n, rr[ax])) / dd[ax];
    if (!(fmin(tp, texit) < dist)) return SWEEP_DIRECT;   /* the light is nearer than both */
    if (!(tp < texit)) {
        /* The ray leaves the grid first: nothing of this domain beyond, but
         * the light's own sample s_0 where it leaves at the light (a light
         * on the domain's boundary), if the domain owns it. */
        *len = fmax(texit, 0.0f);
        if (!(texit < dist * (1.0f - 1e-5f))) {
            float3 g0 = world_to_index(v, lp);
            if (owns(v, g0, dir)) {
                float a0 = tf_sample(tf_pts, tf, sample_volume(vol, v, g0)).w;
                if (a0 > 0.0f) { *has_extra = 1; *extra = sample_depth(a0, light->r); }
            }
        }
        return SWEEP_EXIT;
    }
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
    int nf = 0;
    for (int c = 0; c < 8; ++c) {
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
            >= first) return SWEEP_DIRECT;    /* not computed yet */
        /* A vertex whose ray runs in a bounding face holds only this
         * domain's share of that ray (ownership): not this ray's T. */
        for (int b = 0; b < 3; ++b)
            if ((vi[b] == 0 || vi[b] == rr[b] - 1)
                && (light->directional ? fabs(dd[b]) < FLT_MIN
                                       : grid_coord(ll[b], hh[b], vi[b], rr[b]) == lpp[b]))
                return SWEEP_DIRECT;
        cm[nf] = m;
        cw[nf] = wgt;
        ++nf;
    }
    *len = tp;
    *nc = nf;
    return SWEEP_FACE;
}

/* T(q): the face vertices' weighted sum, in sweep_setup's order. */
inline float sweep_face(__global const float *transmittance, const int *cm, const float *cw,
                        int nc)
{
    float acc = 0.0f;
    for (int c = 0; c < nc; ++c)
        if (cw[c] != 0.0f) acc += cw[c] * transmittance[cm[c]];   /* sweep_setup never lists a 0 */
    return acc;
}

/* T of a vertex marched directly (SWEEP_DIRECT), as shadow_local does. */
inline float sweep_direct(__global const float *vol, const volume_t *v, __global const uchar *occ,
                          int4 mdim, __constant const float *tf_pts, const tf_t *tf,
                          const light_t *light, float3 x)
{
    skip_t sk = {occ, mdim};
    return exp(-light_depth_skip(vol, v, &sk, tf_pts, tf, light, x));
}

#define SWEEP_PARAMS __global const float *vol, volume_t v, \
    __constant const float *tf_pts, tf_t tf, __global const uchar *occ, int4 mdim, \
    light_t light, grid_t grid, \
    __global const int *order, __global const int *level_axes, __global const int4 *runs, \
    int run_shift, int grid_offset, __global float *transmittance

/* This launch's run (above) and its work item w within the launch. */
#define SWEEP_RUN \
    size_t run_off_ = get_global_offset(0); \
    int4 run_ = runs[(run_off_ >> run_shift) - 1]; \
    int start = run_.x, count = run_.y, first = run_.z, w = (int)(get_global_id(0) - run_off_)

/* One vertex per work item: order[start + w]. */
__kernel void sweep_level(SWEEP_PARAMS)
{
    SWEEP_RUN;
    if (w >= count) return;
    transmittance += grid_offset;             /* this light's grid */
    int idx = order[start + w];
    float3 x, dir;
    float len, extra, cw[4];
    int has_extra, cm[4], nc;
    int kind = sweep_setup(vol, &v, tf_pts, &tf, &light, &grid, level_axes, first, idx, &x, &dir,
                           &len, cm, cw, &nc, &has_extra, &extra);
    float T = 1.0f;
    skip_t sk = {occ, mdim};
    float3 blo, bhi;
    /* a segment outside the occupied box samples transparent: tau 0, the
     * sum's own value with no sample taken (segment_clear) */
    int clear = (kind == SWEEP_FACE || kind == SWEEP_EXIT) && occupied_world_box(&sk, &v, &blo, &bhi)
                && segment_clear(blo, bhi, x, dir, len);
    if (kind == SWEEP_FACE) {
        T = sweep_face(transmittance, cm, cw, nc)
          * exp(-(clear ? 0.0f : segment_depth(vol, &v, tf_pts, &tf, x, dir, len,
                                               light.step * SWEEP_STEP, light.step / light.r)));
    } else if (kind == SWEEP_EXIT) {
        float tau = clear ? 0.0f : segment_depth(vol, &v, tf_pts, &tf, x, dir, len,
                                                 light.step * SWEEP_STEP, light.step / light.r);
        if (has_extra) tau += extra;
        T = exp(-tau);
    } else if (kind == SWEEP_DIRECT) {
        T = sweep_direct(vol, &v, occ, mdim, tf_pts, &tf, &light, x);
    }
    transmittance[idx] = T;
}

#if defined(SPAN_DEPTH) && (defined(TF_TABLE) || defined(TF_POINTS))
/* sweep_lanes: SWEEP_LANES vertices per work item, order[start + SWEEP_LANES
 * w + q], side by side (a CPU device, kernels.span_defines): the common
 * case's set-up for every lane in one loop the compiler vectorises
 * (sweep_setup_fast), the other lanes set up alone (sweep_setup); the face
 * vertices' T for all lanes; then sample m of every vertex's segment in
 * vectorised loops over the lanes (position, value, opacity, depth), each
 * lane's compensated sum adding its depth in its own order, as
 * segment_depth does sample by sample: the same T to the bit as
 * sweep_level.  A lane past its segment's end, or at a transparent sample,
 * adds nothing (kahan_lane).  Where segment_depth's spans ran a vertex's ~10
 * samples as two spans of 8, with its sum and log1p one sample at a time,
 * here the lanes run them side by side. */
#ifndef SWEEP_LANES
#define SWEEP_LANES 16
#endif


/* sweep_setup's common case for one lane, without a branch, so that a loop
 * over the lanes vectorises: a point or directional light whose ray to x
 * steps back to the plane inside the grid (SWEEP_FACE), every face vertex of
 * a lower level and none on a bounding face where the light's ray lies in
 * it.  The same operations on the same values, in the same order, as
 * sweep_setup, with the library's length and dot written out as PoCL
 * computes them (not fused; measured the same bits on 2^21 vectors, for
 * lengths whose square lies in [1e-30, 1e30], the range this path keeps;
 * another CPU runtime's library may round them otherwise, and its lanes
 * then differ from sweep_level's by that rounding),
 * and fmin as a select (the same value but for the sign of a zero, which
 * only meets comparisons here; the vectoriser left fmin's loop scalar).
 * Returns SWEEP_FACE in that case; SWEEP_EXIT where the ray leaves the
 * grid before the plane and the light is not at that exit (no light's own
 * sample to add: sweep_setup's EXIT without *extra), *len then its
 * fmax(texit, 0) as a select (the vertices next to the faces that the light
 * sees, a tenth or more of the grid, which sweep_setup took one lane at a
 * time: the sweep 1.10x, docs/performance.md 3); else 0 (sweep_setup then
 * takes the lane). */
inline float lane_sumsq(float x, float y, float z, float a, float b, float c)
{
#pragma OPENCL FP_CONTRACT OFF
    float p = x * a, q = y * b, r = z * c;
    return (p + q) + r;
}

inline int sweep_setup_fast(const light_t *light, const grid_t *grid,
                            __global const int *level_axes, int first, int idx,
                            float *px, float *py, float *pz, float *dx, float *dy, float *dz,
                            float *len, int *cm, float *cw)
{
    int4 res = grid->res;
    int i = idx % res.x, j = (idx / res.x) % res.y, k = idx / (res.x * res.y);
    /* shadow_vertex */
    float x = grid_coord(grid->lo.x, grid->hi.x, i, res.x);
    float y = grid_coord(grid->lo.y, grid->hi.y, j, res.y);
    float z = grid_coord(grid->lo.z, grid->hi.z, k, res.z);
    *px = x; *py = y; *pz = z;
    /* light_ray */
    float ex = x - light->position.x, ey = y - light->position.y, ez = z - light->position.z;
    float ss = lane_sumsq(ex, ey, ez, ex, ey, ez);
    float ln = __builtin_sqrtf(ss);
    float D = lane_sumsq(ex, ey, ez, light->direction.x, light->direction.y, light->direction.z);
    int dl = light->directional;
    float d0 = dl ? light->direction.x : ex / ln;
    float d1 = dl ? light->direction.y : ey / ln;
    float d2 = dl ? light->direction.z : ez / ln;
    float dist = dl ? D : ln;
    int ok = dl ? D > 0.0f : ((ss >= 1e-30f) & (ss <= 1e30f));
    float lp0 = dl ? x - D * d0 : light->position.x;
    float lp1 = dl ? y - D * d1 : light->position.y;
    float lp2 = dl ? z - D * d2 : light->position.z;
    *dx = d0; *dy = d1; *dz = d2;
    /* texit and the dominant axis, axis by axis in order */
    float texit = INFINITY, best = 0.0f;
    int ax = -1;
    int u0 = !((fabs(d0) < FLT_MIN) | (res.x < 2));
    float t0 = (x - (d0 > 0.0f ? grid->lo.x : grid->hi.x)) / d0;
    texit = (u0 & (t0 < texit)) ? t0 : texit;
    float r0 = fabs(d0) * (float)(res.x - 1) / (grid->hi.x - grid->lo.x);
    int b0 = u0 & (r0 > best); best = b0 ? r0 : best; ax = b0 ? 0 : ax;
    int u1 = !((fabs(d1) < FLT_MIN) | (res.y < 2));
    float t1 = (y - (d1 > 0.0f ? grid->lo.y : grid->hi.y)) / d1;
    texit = (u1 & (t1 < texit)) ? t1 : texit;
    float r1 = fabs(d1) * (float)(res.y - 1) / (grid->hi.y - grid->lo.y);
    int b1 = u1 & (r1 > best); best = b1 ? r1 : best; ax = b1 ? 1 : ax;
    int u2 = !((fabs(d2) < FLT_MIN) | (res.z < 2));
    float t2 = (z - (d2 > 0.0f ? grid->lo.z : grid->hi.z)) / d2;
    texit = (u2 & (t2 < texit)) ? t2 : texit;
    float r2 = fabs(d2) * (float)(res.z - 1) / (grid->hi.z - grid->lo.z);
    int b2 = u2 & (r2 > best); ax = b2 ? 2 : ax;
    int in_face = ((fabs(d0) < FLT_MIN) & ((i == 0) | (i == res.x - 1)))
                | ((fabs(d1) < FLT_MIN) & ((j == 0) | (j == res.y - 1)))
                | ((fabs(d2) < FLT_MIN) & ((k == 0) | (k == res.z - 1)));
    ok = ok & (ax >= 0) & !in_face;
    /* the plane to step back to, on the dominant axis */
    int a1 = ax == 1, a2 = ax == 2;
    int id_ax = a2 ? k : (a1 ? j : i), rr_ax = a2 ? res.z : (a1 ? res.y : res.x);
    float x_ax = a2 ? z : (a1 ? y : x), d_ax = a2 ? d2 : (a1 ? d1 : d0);
    float lo_ax = a2 ? grid->lo.z : (a1 ? grid->lo.y : grid->lo.x);
    float hi_ax = a2 ? grid->hi.z : (a1 ? grid->hi.y : grid->hi.x);
    int sa = d_ax > 0.0f ? 1 : -1;
    int n = id_ax - SWEEP_SPAN * sa;
    float tq = (x_ax - grid_coord(lo_ax, hi_ax, n, rr_ax)) / d_ax;
    float tp = ((n < 0) | (n >= rr_ax)) ? INFINITY : tq;
    float tnear = (tp < texit) ? tp : texit;
    int exits = ok & (tnear < dist) & !(tp < texit) & (texit < dist * (1.0f - 1e-5f));
    ok = ok & (tnear < dist) & (tp < texit);
    /* q, and the cell of the plane around it */
    float q0 = x - tp * d0, q1 = y - tp * d1, q2 = z - tp * d2;
    float g0 = (q0 - grid->lo.x) / (grid->hi.x - grid->lo.x) * (float)(res.x - 1);
    float g1 = (q1 - grid->lo.y) / (grid->hi.y - grid->lo.y) * (float)(res.y - 1);
    float g2 = (q2 - grid->lo.z) / (grid->hi.z - grid->lo.z) * (float)(res.z - 1);
    int n0 = clamp((int)floor(g0), 0, max(res.x - 2, 0));
    int n1 = clamp((int)floor(g1), 0, max(res.y - 2, 0));
    int n2 = clamp((int)floor(g2), 0, max(res.z - 2, 0));
    float f0 = res.x < 2 ? 0.0f : clamp(g0 - (float)n0, 0.0f, 1.0f);
    float f1 = res.y < 2 ? 0.0f : clamp(g1 - (float)n1, 0.0f, 1.0f);
    float f2 = res.z < 2 ? 0.0f : clamp(g2 - (float)n2, 0.0f, 1.0f);
    int c0 = ax == 0 ? n : n0, c1 = a1 ? n : n1, c2 = a2 ? n : n2;
    f0 = ax == 0 ? 0.0f : f0; f1 = a1 ? 0.0f : f1; f2 = a2 ? 0.0f : f2;
    /* the four face vertices in sweep_setup's order: the two other axes
     * (b < c) with offsets (0,0), (1,0), (0,1), (1,1) */
#pragma unroll
    for (int s = 0; s < 4; ++s) {
        int ob = s & 1, oc = s >> 1;
        int o0 = ax == 0 ? 0 : ob;
        int o1 = a1 ? 0 : (ax == 0 ? ob : oc);
        int o2 = a2 ? 0 : oc;
        float w0 = o0 ? f0 : 1.0f - f0, w1 = o1 ? f1 : 1.0f - f1, w2 = o2 ? f2 : 1.0f - f2;
        /* (1 w_b) w_c: sweep_setup's product over the axes but ax, in order */
        float wb = ax == 0 ? w1 : w0, wc = a2 ? w1 : w2;
        float wgt = (1.0f * wb) * wc;
        int v0 = c0 + o0, v1 = c1 + o1, v2 = c2 + o2;
        int used = wgt != 0.0f;
        /* read whether used or not (the index is clamped): a load under a
         * condition is control flow the vectoriser cannot make a select,
         * and it left sweep_lanes' set-up loop scalar */
        int lev_all = level_axes[clamp(v0, 0, res.x - 1)]
                    + level_axes[res.x + clamp(v1, 0, res.y - 1)]
                    + level_axes[res.x + res.y + clamp(v2, 0, res.z - 1)];
        int lev = used ? lev_all : 0;
        int bad = used & (lev >= first);
        int face0 = ((v0 == 0) | (v0 == res.x - 1))
                  & (dl ? fabs(d0) < FLT_MIN : grid_coord(grid->lo.x, grid->hi.x, v0, res.x) == lp0);
        int face1 = ((v1 == 0) | (v1 == res.y - 1))
                  & (dl ? fabs(d1) < FLT_MIN : grid_coord(grid->lo.y, grid->hi.y, v1, res.y) == lp1);
        int face2 = ((v2 == 0) | (v2 == res.z - 1))
                  & (dl ? fabs(d2) < FLT_MIN : grid_coord(grid->lo.z, grid->hi.z, v2, res.z) == lp2);
        bad |= used & (face0 | face1 | face2);
        ok = ok & !bad;
        cm[s] = v0 + res.x * (v1 + res.y * v2);
        cw[s] = used ? wgt : 0.0f;
    }
    *len = exits ? (texit > 0.0f ? texit : 0.0f) : tp;
    return ok ? SWEEP_FACE : (exits ? SWEEP_EXIT : 0);
}

__kernel void sweep_lanes(SWEEP_PARAMS)
{
    SWEEP_RUN;
    if (w * SWEEP_LANES >= count) return;
    transmittance += grid_offset;             /* this light's grid */
    int vid[SWEEP_LANES], kind[SWEEP_LANES], has_extra[SWEEP_LANES], n[SWEEP_LANES];
    int cm[SWEEP_LANES][4], nc[SWEEP_LANES];
    float cw[SWEEP_LANES][4];
    float px[SWEEP_LANES], py[SWEEP_LANES], pz[SWEEP_LANES];
    float dx[SWEEP_LANES], dy[SWEEP_LANES], dz[SWEEP_LANES];
    float acc[SWEEP_LANES], extra[SWEEP_LANES], h[SWEEP_LANES], r[SWEEP_LANES];
    float tau[SWEEP_LANES], comp[SWEEP_LANES];
    int nmax = 0;
    float unit = light.step / light.r;
    skip_t sk = {occ, mdim};
    float3 blo, bhi;
    int cut = occupied_world_box(&sk, &v, &blo, &bhi);
    float lens[SWEEP_LANES];
    int fast[SWEEP_LANES];
#pragma clang loop unroll(disable)
    for (int q = 0; q < SWEEP_LANES; ++q) {   /* vectorised: the common case, all lanes */
        int at = w * SWEEP_LANES + q;
        /* order read unconditionally (its index clamped), as level_axes in
         * sweep_setup_fast: with the read under `at < count` the loop
         * stayed scalar, a vertex's set-up two fifths of the sweep; in
         * vectors the sweep is 1.5x faster (docs/performance.md 2;
         * tests/test_vectorised.py counts the loops vectorised) */
        int ord = order[start + min(at, count - 1)];
        vid[q] = at < count ? ord : -1;
        int kf = sweep_setup_fast(&light, &grid, level_axes, first, max(vid[q], 0), &px[q], &py[q],
                                  &pz[q], &dx[q], &dy[q], &dz[q], &lens[q], cm[q], cw[q]);
        fast[q] = vid[q] >= 0 ? kf : 0;
    }
#pragma clang loop vectorize(disable)
    for (int q = 0; q < SWEEP_LANES; ++q) {   /* the other lanes alone: sweep_setup */
        float len = lens[q];
        extra[q] = 0.0f; has_extra[q] = 0;
        if (fast[q]) {
            kind[q] = fast[q];
            nc[q] = fast[q] == SWEEP_FACE ? 4 : 0;
        } else {
            float3 x = (float3)(0.0f), dir = (float3)(0.0f, 0.0f, 1.0f);
            nc[q] = 0;
            kind[q] = vid[q] < 0 ? SWEEP_ONE
                    : sweep_setup(vol, &v, tf_pts, &tf, &light, &grid, level_axes, first, vid[q],
                                  &x, &dir, &len, cm[q], cw[q], &nc[q], &has_extra[q], &extra[q]);
            px[q] = x.x; py[q] = x.y; pz[q] = x.z;
            dx[q] = dir.x; dy[q] = dir.y; dz[q] = dir.z;
        }
        /* segment_depth's n equal parts of the segment, their opacity
         * corrected for their length */
        int seg = kind[q] == SWEEP_FACE || kind[q] == SWEEP_EXIT;
        /* a segment outside the occupied box samples transparent: tau 0,
         * the sum's own value with no sample taken (segment_clear) */
        seg = seg && !(cut && segment_clear(blo, bhi, (float3)(px[q], py[q], pz[q]),
                                            (float3)(dx[q], dy[q], dz[q]), len));
        n[q] = seg ? max(1, (int)ceil(len / (light.step * SWEEP_STEP))) : 0;
        h[q] = seg ? len / (float)n[q] : 0.0f;
        r[q] = h[q] / unit;
        tau[q] = 0.0f; comp[q] = 0.0f;
        nmax = max(nmax, n[q]);
    }
#pragma clang loop vectorize(disable)
    for (int q = 0; q < SWEEP_LANES; ++q)     /* the face vertices' T, all lanes' reads at once */
        acc[q] = sweep_face(transmittance, cm[q], cw[q], nc[q]);
    SPAN_TF_POINTS(P, tf_pts);
    for (int m = 0; m < nmax; ++m) {
        float val[SWEEP_LANES], a[SWEEP_LANES];
        int nan_any = 0;
        for (int q = 0; q < SWEEP_LANES; ++q) {   /* vectorised: segment_depth's positions */
            float t = ((float)min(m, max(n[q] - 1, 0)) + 0.5f) * h[q];
            float gx = (px[q] - t * dx[q] - v.origin.x) * v.inv_spacing.x;
            float gy = (py[q] - t * dy[q] - v.origin.y) * v.inv_spacing.y;
            float gz = (pz[q] - t * dz[q] - v.origin.z) * v.inv_spacing.z;
            float s = span_sample(vol, &v, gx, gy, gz);
            val[q] = s;
            nan_any |= isnan(s) & (m < n[q]);
        }
#pragma clang loop unroll(disable)
        for (int q = 0; q < SWEEP_LANES; ++q)     /* vectorised */
            a[q] = span_light_w(tf_pts, P, &tf, val[q]);
        if (nan_any)                              /* rare: the exact rule (sample_volume) */
            for (int q = 0; q < SWEEP_LANES; ++q)
                if (m < n[q] && isnan(val[q])) {
                    float3 x = (float3)(px[q], py[q], pz[q]), dir = (float3)(dx[q], dy[q], dz[q]);
                    a[q] = tf_sample(tf_pts, &tf, sample_volume(vol, &v, world_to_index(
                               &v, x - (((float)m + 0.5f) * h[q]) * dir))).w;
                }
#pragma clang loop unroll(disable)
        for (int q = 0; q < SWEEP_LANES; ++q)     /* vectorised: each lane's sum in its order */
            kahan_lane(&tau[q], &comp[q], sample_depth(a[q], r[q]), m < n[q] && a[q] > 0.0f);
    }
#pragma clang loop vectorize(disable)
    for (int q = 0; q < SWEEP_LANES; ++q) {
        if (vid[q] < 0) continue;
        float T = 1.0f;
        if (kind[q] == SWEEP_FACE) {
            T = acc[q] * exp(-tau[q]);
        } else if (kind[q] == SWEEP_EXIT) {
            float t = tau[q];
            if (has_extra[q]) t += extra[q];
            T = exp(-t);
        } else if (kind[q] == SWEEP_DIRECT) {
            T = sweep_direct(vol, &v, occ, mdim, tf_pts, &tf, &light,
                             (float3)(px[q], py[q], pz[q]));
        }
        transmittance[vid[q]] = T;
    }
}
#endif
