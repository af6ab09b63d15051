/* Ray casting of one block into its partial image (paper 3.3.1, MODEL.md 3
 * and 5).  SHADING is fixed at build time: 0 none, 1 shadow, 2 exact, 3 phong;
 * each mode's kernel takes only the arguments it reads (SHADING_ARGS) and
 * shades a sample in its own shade() (MODEL.md 5).  Built with COUNT_SAMPLES
 * (miniapp-bench only) alpha holds the number of samples the pixel took.  One work item per pixel
 * of the block's screen rectangle. */
#include "common.h"

#ifndef SHADING
#define SHADING 0
#endif
/* RENDER_KERNEL (render/__init__.py): the one kernel the program holds, 1
 * render, 2 render_lanes, 3 render_spans; 0 (undefined): all three.  A build
 * compiles every kernel of the program, used or not: PoCL's first build of
 * the three took 0.66-1.6 s, of render_lanes alone 0.43 s. */
#ifndef RENDER_KERNEL
#define RENDER_KERNEL 0
#endif

#if SHADING == 1
/* shadow: the rank's shadow grids over its domain, one per light (MODEL.md 6) */
#define SHADING_ARGS __global const float *shadow, grid_t sgrid, \
    __constant const light_t *lights, int nlights,
#elif SHADING == 2
/* exact: the whole volume, its macrocells, and the lights to march towards */
#define SHADING_ARGS __global const float *whole, volume_t w, \
    __global const uchar *wocc, int4 wmdim, __constant const light_t *lights, int nlights,
#elif SHADING == 3
/* phong: the lights, the coefficients and the spacing of the gradient */
#define SHADING_ARGS __constant const light_t *lights, int nlights, phong_t ph,
#else
#define SHADING_ARGS
#endif

#if SHADING == 3
/* x^s for x >= 0 (MODEL.md 5's specular term).  Built with SPECULAR_POWER
 * (the scene's shininess s, an integer of at most 128:
 * kernels.phong_defines) by repeated squaring, common.h pown_squaring:
 * within (s - 1) u of x^s, and render_lanes' phong 1.13x faster than by
 * exp and log (docs/performance.md 2).  Otherwise as exp2(s log2 x), or on a CPU
 * target as common.h's own exp(s log x) (inlined, so render_spans
 * vectorises it): within an ulp or two of pow (measured 1.2e-7 on the
 * images), half its cost on PoCL, where pow was half of phong's render
 * time.  0^s = 0 for s > 0, 0^0 = 1. */
inline float specular_power(float x, float s)
{
#if defined(SPECULAR_POWER)
    return pown_squaring(x, SPECULAR_POWER);
#elif defined(OWN_MATH)
    return x > 0.0f ? m_exp(s * m_log_pos(x)) : (s == 0.0f ? 1.0f : 0.0f);
#else
    return x > 0.0f ? exp2(s * log2(x)) : (s == 0.0f ? 1.0f : 0.0f);
#endif
}

/* Phong's vector arithmetic (MODEL.md 5) on three scalars, the same in
 * render and render_spans: the length scaled by the largest component (no
 * square overflows or underflows; NaN or inf give a length that is not
 * finite, which the caller tests), a unit vector (a zero vector stays
 * zero, as OpenCL's normalize), a dot product. */
/* SQRT3: cl/common.h's square root. */
inline float len3(float x, float y, float z)
{
    float m = fmax(fabs(x), fmax(fabs(y), fabs(z)));
    float a = x / m, b = y / m, c = z / m;
    float r = m * SQRT3(a * a + b * b + c * c);   /* unconditional: no branch around it */
    return m > 0.0f ? r : m + x + y + z;
}

inline void unit3(float *x, float *y, float *z)
{
    float l = len3(*x, *y, *z);
    *x = l > 0.0f ? *x / l : *x;
    *y = l > 0.0f ? *y / l : *y;
    *z = l > 0.0f ? *z / l : *z;
}

inline float dot3(float ax, float ay, float az, float bx, float by, float bz)
{
    return ax * bx + ay * by + az * bz;
}

/* Light l's diffuse and specular terms at p for the unit normal n and the
 * unit direction vv to the eye (MODEL.md 5: VTK's two-sided Blinn-Phong). */
inline void phong_terms(const light_t *l, float px, float py, float pz, float nx, float ny,
                        float nz, float vx, float vy, float vz, float shininess,
                        float *diffuse, float *spec)
{
    /* towards the light */
    float lx = -l->direction.x, ly = -l->direction.y, lz = -l->direction.z;
    if (!l->directional) {
        lx = l->position.x - px; ly = l->position.y - py; lz = l->position.z - pz;
        unit3(&lx, &ly, &lz);
    }
    float hx = lx + vx, hy = ly + vy, hz = lz + vz;
    unit3(&hx, &hy, &hz);
    *diffuse += l->intensity * fabs(dot3(nx, ny, nz, lx, ly, lz));
    *spec += l->intensity * specular_power(fabs(dot3(nx, ny, nz, hx, hy, hz)), shininess);
}

/* The unit normals of n gradients (render_spans' span, render_lanes'
 * lanes), in place, each lit where its length is finite and not 0 (as
 * render), and their terms' sums set to 0: a loop the compiler vectorises
 * (n a constant where this is inlined). */
inline void phong_normals(int n, float *nx, float *ny, float *nz, int *lit, float *dif, float *spc)
{
#pragma clang loop unroll(disable) vectorize(enable)
    for (int q = 0; q < n; ++q) {
        float nl = len3(nx[q], ny[q], nz[q]);
        lit[q] = nl > 0.0f && nl < INFINITY;     /* finite, not NaN */
        nx[q] /= nl; ny[q] /= nl; nz[q] /= nl;
        dif[q] = 0.0f; spc[q] = 0.0f;
    }
}
#endif

/* The arguments of render and render_lanes: the block's (DeviceBlock.args),
 * the camera, the view table, the mode's, the partial image. */
#define RENDER_PARAMS __global const float *vol, volume_t v, \
    __constant const float *tf_pts, tf_t tf, __global const uchar *occ, int4 mdim, \
    camera_t cam, VIEW_TABLE_ARG SHADING_ARGS __global float4 *out

/* Pixel (px, py) of the partial image (render, render_spans): its view
 * ray's unit direction (MODEL.md 3) and its owned samples k0 .. k1 within a
 * step of the occupied box (sk's), as light_run: the clip widened by half a
 * cell, so that float rounding in it never drops an owned sample, cut to
 * the box (occupied_run), then owned_run; 0 if there are none. */
inline int view_run(const volume_t *v, const skip_t *sk, const camera_t *cam, int px, int py,
                    float3 *dir, int *k0, int *k1)
{
    *dir = pixel_ray(cam, cam->rect.x + px, cam->rect.y + py);
    float3 o = cam->eye.xyz, lo, hi, sp = 1.0f / v->inv_spacing.xyz;
    owned_box(v, &lo, &hi);
    float t0, t1;
    if (!(clip_ray(o, *dir, lo - 0.5f * sp, hi + 0.5f * sp, &t0, &t1) && t1 >= 0.0f)) return 0;
    return clipped_run(v, sk, o, *dir, cam->step, t0, t1, k0, k1);
}

#if RENDER_KERNEL == 0 || RENDER_KERNEL == 1
__kernel void render(RENDER_PARAMS)
{
    int px = get_global_id(0), py = get_global_id(1);
    if (px >= cam.rect.z || py >= cam.rect.w) return;
    float3 dir, o = cam.eye.xyz;
    int k0, k1;
    float4 result = (float4)(0.0f);
    skip_t sk = {occ, mdim};
    if (view_run(&v, &sk, &cam, px, py, &dir, &k0, &k1)) {
#if SHADING == 2
        skip_t wsk = {wocc, wmdim};
#endif
        skip_state_t skip = skip_start(&v, o, dir, cam.step, &sk);
        ray_acc_t acc = ray_acc_init();
#ifdef COUNT_SAMPLES
        int nsamp = 0;                           /* miniapp-bench: samples taken */
#endif
        for (int k = k0, next = k0; k <= k1; k = next) {
            next = k + 1;
            float3 p = ray_point(o, dir, k, cam.step);
            float3 g = world_to_index(&v, p);
            if (skip_sample(&skip, &sk, &v, g, o, dir, cam.step, k, &next)) continue;
#ifdef COUNT_SAMPLES
            ++nsamp;
#endif
            float4 c = view_sample(tf_pts, VIEW_TABLE, &tf, sample_volume(vol, &v, g));
            if (!(c.w > 0.0f)) {                 /* transparent: no shading work, */
                skip.on = 1;                     /* and look for empty space */
                continue;
            }
            float3 rgb = c.xyz;
#if SHADING == 1
            /* MODEL.md 4-6: S = sum_l intensity_l T_l, T_l from light l's grid */
            size_t n = (size_t)sgrid.res.x * sgrid.res.y * sgrid.res.z;
            float S = 0.0f;
            for (int l = 0; l < nlights; ++l)
                S += lights[l].intensity
                   * shadow_lookup(shadow + l * n, sgrid.res, sgrid.lo.xyz, sgrid.hi.xyz, p);
            rgb *= cam.ambient + (1.0f - cam.ambient) * S;
#elif SHADING == 2
            /* MODEL.md 5: each T_l by a light march through the whole volume */
            float S = 0.0f;
            for (int l = 0; l < nlights; ++l) {
                light_t light = lights[l];
                S += light.intensity * exp_neg(-light_depth_skip(whole, &w, &wsk, tf_pts, &tf,
                                                                 &light, p));
            }
            rgb *= cam.ambient + (1.0f - cam.ambient) * S;
#elif SHADING == 3
            /* Trilinear gradient (MODEL.md 5), VTK's two-sided Blinn-Phong
             * summed over the lights. */
            cell_t cell = cell_at(&v, g);
            float3 n = gradient_at(vol, &v, ph.spacing.xyz, &cell);
            float nl = len3(n.x, n.y, n.z);
            if (nl > 0.0f && nl < INFINITY) {      /* finite, not NaN */
                n /= nl;
                float diffuse = 0.0f, spec = 0.0f;
                for (int l = 0; l < nlights; ++l) {
                    light_t light = lights[l];
                    phong_terms(&light, p.x, p.y, p.z, n.x, n.y, n.z, -dir.x, -dir.y, -dir.z,
                                ph.shininess, &diffuse, &spec);
                }
                rgb = rgb * (cam.ambient + ph.diffuse * diffuse) + ph.specular * spec;
            } else {
                rgb *= cam.ambient;
            }
#endif
            if (ray_acc_add(&acc, view_step(c.w, cam.r_view), rgb)) break;
        }
        result = ray_acc_result(&acc);
#ifdef COUNT_SAMPLES
        result.w = (float)nsamp;                 /* a counting build only */
#endif
    }
    out[py * cam.rect.z + px] = result;
}
#endif

#if (defined(TF_TABLE) || defined(TF_POINTS)) && (SHADING == 0 || SHADING == 1 || SHADING == 3)
#if SHADING == 3
/* Phong's colours of the lanes of `on` (MODEL.md 5, as render and
 * render_spans: the trilinear gradient, its NaN rule, VTK's two-sided
 * Blinn-Phong over the lights in order), each lane's numbers in loops over
 * the lanes that the compiler vectorises; the other lanes' colours are
 * left as they are. */
inline void phong_lanes(__global const float *vol, const volume_t *v,
                        __constant const light_t *lights, int nlights, const phong_t *ph,
                        float ambient, lanes3_t g, const floatL *corners, lanes3_t p,
                        lanes3_t dir, intL on, lanes3_t *rgb)
{
    float pq[3][LANES_W], vq[3][LANES_W], cq[3][LANES_W];
    float nx[LANES_W], ny[LANES_W], nz[LANES_W], dif[LANES_W], spc[LANES_W];
    int onq[LANES_W], lit[LANES_W], nan_any = 0;
    lanes_store(p.x, pq[0]); lanes_store(p.y, pq[1]); lanes_store(p.z, pq[2]);
    lanes_store(-dir.x, vq[0]); lanes_store(-dir.y, vq[1]); lanes_store(-dir.z, vq[2]);
    lanes_store(rgb->x, cq[0]); lanes_store(rgb->y, cq[1]); lanes_store(rgb->z, cq[2]);
    lanes_store(on, onq);
    gradient_lanes(vol, v, ph->spacing.xyz, g, corners, on, nx, ny, nz);
#pragma clang loop unroll(disable) vectorize(enable)
    for (int q = 0; q < LANES_W; ++q)            /* vectorised */
        nan_any |= onq[q] & (isnan(nx[q]) | isnan(ny[q]) | isnan(nz[q]));
    if (nan_any) {                               /* rare: gradient_at's rule */
        float gq[3][LANES_W];
        lanes_store(g.x, gq[0]); lanes_store(g.y, gq[1]); lanes_store(g.z, gq[2]);
        for (int q = 0; q < LANES_W; ++q)
            if (onq[q] && (isnan(nx[q]) || isnan(ny[q]) || isnan(nz[q]))) {
                cell_t cell = cell_at(v, (float3)(gq[0][q], gq[1][q], gq[2][q]));
                float3 n3 = gradient_at(vol, v, ph->spacing.xyz, &cell);
                nx[q] = n3.x; ny[q] = n3.y; nz[q] = n3.z;
            }
    }
    phong_normals(LANES_W, nx, ny, nz, lit, dif, spc);
    for (int l = 0; l < nlights; ++l) {
        light_t light = lights[l];
#pragma clang loop unroll(disable) vectorize(enable)
        for (int q = 0; q < LANES_W; ++q)       /* vectorised */
            phong_terms(&light, pq[0][q], pq[1][q], pq[2][q], nx[q], ny[q], nz[q], vq[0][q],
                        vq[1][q], vq[2][q], ph->shininess, &dif[q], &spc[q]);
    }
    /* Each channel's value chosen in a local and stored once: written as
     * one nested ?: and stored, the compiler splits the store by case and
     * the vectorised loop stores each case masked (vmaskmovps, slow on Zen
     * 3; span_tf_lookup). */
#pragma clang loop unroll(disable) vectorize(enable)
    for (int q = 0; q < LANES_W; ++q) {         /* vectorised */
        float shade = ambient + ph->diffuse * dif[q], add = ph->specular * spc[q];
#define PHONG_LANE(C_) { \
            float lit_ = cq[C_][q] * shade + add, unlit_ = cq[C_][q] * ambient; \
            float s_ = lit[q] ? lit_ : unlit_; \
            cq[C_][q] = onq[q] ? s_ : cq[C_][q]; }
        PHONG_LANE(0) PHONG_LANE(1) PHONG_LANE(2)
#undef PHONG_LANE
    }
    rgb->x = lanes_loadf(cq[0]); rgb->y = lanes_loadf(cq[1]); rgb->z = lanes_loadf(cq[2]);
}
#endif

/* render_lanes: the render kernel with LANES_W rays per work item (4 or 8,
 * render/__init__.py), a block of pixels (lanes_pixel), in floatL lanes
 * (common.h "rays in lanes"): on a CPU device, where PoCL runs one ray per
 * work item in scalar code, this is SIMD across rays (docs/performance.md
 * 2).  The same arguments as render and, lane by lane, the same samples,
 * skips and arithmetic: each lane keeps
 * its own sample index k, its own owned run (owned_run) and its own masks
 * (empty space, termination), so a lane takes the steps its ray takes in
 * render.  Built for the modes none, shadow and phong, with the view table
 * (TF_TABLE) or the exact function (its TF_POINTS points unrolled, as
 * render_spans: a loop over the lanes of span_tf_lookup, the optical depth,
 * a'_k, exp(-tau) and each lane's compensated sum, which the compiler
 * vectorises across the lanes; the same operations as render's on each
 * lane; phong's in phong_lanes).  Each step prefetches the cells the lanes
 * sample PREFETCH_STEPS later (prefetch_cells_lanes). */
#if RENDER_KERNEL == 0 || RENDER_KERNEL == 2
__kernel void render_lanes(RENDER_PARAMS)
{
    int qx = get_global_id(0), qy = get_global_id(1);
    if (lanes_pixel(qx, qy, 0).x >= cam.rect.z || lanes_pixel(qx, qy, 0).y >= cam.rect.w) return;
    float3 o = cam.eye.xyz;
    float3 lo, hi, sp = 1.0f / v.inv_spacing.xyz;
    owned_box(&v, &lo, &hi);
    skip_t sk = {occ, mdim};
    /* Each lane's ray, as render's view_run, in lanes: its direction, the
     * clip widened by half a cell, 1 / d for the jumps (skip_start's); the
     * pixels past the rectangle take its last ones and no samples. */
    int px[LANES_W], py[LANES_W], in_rect[LANES_W];
    for (int r = 0; r < LANES_W; ++r) {
        int2 q = lanes_pixel(qx, qy, r);
        px[r] = cam.rect.x + min(q.x, cam.rect.z - 1);
        py[r] = cam.rect.y + min(q.y, cam.rect.w - 1);
        in_rect[r] = q.x < cam.rect.z && q.y < cam.rect.w ? -1 : 0;
    }
    lanes3_t dir = pixel_ray_lanes(&cam, lanes_loadi(px), lanes_loadi(py));
    floatL t0, t1;
    intL hit = lanes_loadi(in_rect) & clip_ray_lanes(o, dir, lo - 0.5f * sp, hi + 0.5f * sp, &t0, &t1)
               & (t1 >= 0.0f);
    intL k = select((intL)(1), max((intL)(0), convert_intL(floor(t0 / cam.step)) - 1), hit);
    intL kend = select((intL)(0), convert_intL(ceil(t1 / cam.step)) + 1, hit);   /* 1 > 0: none */
    lanes3_t inv_d = {select(1.0f / dir.x, (floatL)(0.0f), fabs(dir.x) < FLT_MIN),
                      select(1.0f / dir.y, (floatL)(0.0f), fabs(dir.y) < FLT_MIN),
                      select(1.0f / dir.z, (floatL)(0.0f), fabs(dir.z) < FLT_MIN)};
    skip_state_t s0 = skip_start(&v, o, (float3)(1.0f, 0.0f, 0.0f), cam.step, &sk);
    float jump_err = s0.err, inv_step = s0.inv_step;   /* the same for every lane */
    lanes3_t dg = lanes_index_step(&v, dir, cam.step);
    occupied_run_lanes(&sk, &v, o, dir, cam.step, hit, &k, &kend);   /* the box first, as view_run */
    owned_run_lanes(&v, o, dir, cam.step, &k, &kend);   /* then view_run's owned_run, in lanes */
    intL live = k <= kend;                       /* -1: the lane's ray goes on */
    intL skip_on = occ != 0 ? -1 : 0, skip_last = -1, skip_full = -1;   /* skip_state_t, per lane */
    lanes3_t C = {(floatL)(0.0f), (floatL)(0.0f), (floatL)(0.0f)};
#ifdef TF_TABLE
    floatL T = 1.0f;
    float T_stop = exp(-ERT_TAU);
    float u_clear = -1.0f;                       /* the table's is tf.table_clear */
#else
    floatL tau = 0.0f, comp = 0.0f;              /* ray_acc_t's, per lane */
    float P[5 * TF_POINTS];                      /* the points, private: registers */
    span_tf_points(tf_pts, P);
    float u_clear = span_tf_clear_below(P);      /* below it: opacity 0 */
#endif
#if SHADING == 1
    size_t n = (size_t)sgrid.res.x * sgrid.res.y * sgrid.res.z;
#endif
#ifdef COUNT_SAMPLES
    intL nsamp = 0;
#endif
    while (lanes_any(live)) {
        intL next = k + 1;
        lanes3_t p = lanes_ray_point(o, dir, k, cam.step);
        lanes3_t g = lanes_index(&v, p);
        prefetch_cells_lanes(vol, &v, g, dg);   /* the cells PREFETCH_STEPS ahead */
        intL act = live;                         /* owned: k0 .. k1 is the owned run */
        intL check = act & skip_on;
        intL known = check & (k <= skip_full);   /* skip_sample, per lane */
        skip_on &= ~known;
        check &= ~known;
        if (lanes_any(check)) {
            intL mx, my, mz, f;
            intL empty = check & empty_macrocell_lanes(&sk, &v, g, &mx, &my, &mz, &f);
            intL full = check & ~empty;          /* an occupied macrocell: fetch */
            skip_on &= ~full;
            intL jump = empty & (f != skip_last);
            if (lanes_any(full | jump)) {
                floatL ie, te = macrocell_exit_lanes(&v, mx, my, mz, inv_d, o, dir, &ie);
                skip_full = select(skip_full, convert_intL(floor(te / cam.step)), full);
                next = select(next, jump_past_lanes(te, ie, jump_err, cam.step, inv_step, k), jump);
            }
            skip_last = select(skip_last, f, empty);
            act &= ~empty;
        }
        if (lanes_any(act)) {
#ifdef COUNT_SAMPLES
            nsamp -= act;
#endif
            lanes3_t rgb;
            floatL a;
            floatL corners[8];                   /* the cell's, for phong's gradient */
            floatL val = sample_volume_lanes_at(vol, &v, g, corners);
            /* Every active lane below the function's transparent start:
             * opacity 0 there, so no lookup (the same samples cleared;
             * with the table 1.06-1.10x, with the exact function 1.02x on
             * the 256^3 scene, docs/performance.md 2). */
            if (lanes_tf_clear(&tf, val, act, u_clear)) {
                rgb.x = 0.0f; rgb.y = 0.0f; rgb.z = 0.0f;
                a = 0.0f;
            } else {
#ifdef TF_TABLE
                tf_table_at_lanes(VIEW_TABLE, &tf, val, &rgb, &a);
#else
                float vq[LANES_W], rq[LANES_W], gq[LANES_W], bq[LANES_W], aq[LANES_W];
                lanes_store(val, vq);            /* tf_lookup per lane (span_tf_lookup) */
#pragma clang loop unroll(disable) vectorize(enable)
                for (int q = 0; q < LANES_W; ++q)    /* vectorised */
                    span_tf_lookup(P, &tf, vq[q], &rq[q], &gq[q], &bq[q], &aq[q]);
                rgb.x = lanes_loadf(rq); rgb.y = lanes_loadf(gq); rgb.z = lanes_loadf(bq);
                a = lanes_loadf(aq);
#endif
            }
            intL clear = act & !(a > 0.0f);      /* transparent: look for empty space */
            if (sk.occ != 0) skip_on |= clear;
            act &= a > 0.0f;
#if SHADING == 1
            if (lanes_any(act)) {                /* MODEL.md 4-6, as render */
                /* the first light outside the loop (0 + x = x: render's
                 * sum): with the loop alone 1.05-1.07x slower, a scene of
                 * one light (docs/performance.md 2) */
                floatL S = lights[0].intensity
                         * shadow_lookup_lanes(shadow, sgrid.res, sgrid.lo.xyz, sgrid.hi.xyz, p);
                for (int l = 1; l < nlights; ++l)
                    S += lights[l].intensity
                       * shadow_lookup_lanes(shadow + l * n, sgrid.res, sgrid.lo.xyz, sgrid.hi.xyz, p);
                floatL lit = cam.ambient + (1.0f - cam.ambient) * S;
                rgb.x *= lit; rgb.y *= lit; rgb.z *= lit;
            }
#elif SHADING == 3
            if (lanes_any(act))                  /* MODEL.md 5, as render */
                phong_lanes(vol, &v, lights, nlights, &ph, cam.ambient, g, corners, p, dir, act,
                            &rgb);
#endif
#ifdef TF_TABLE
            floatL Ta = T * a;                   /* ray_acc_add, the active lanes */
            C.x = select(C.x, C.x + Ta * rgb.x, act);
            C.y = select(C.y, C.y + Ta * rgb.y, act);
            C.z = select(C.z, C.z + Ta * rgb.z, act);
            T = select(T, T * (1.0f - a), act);
            live &= ~(act & (T < T_stop));
#else
            /* ray_acc_add (exact) on each active lane: a'_k = -expm1(-tau_k),
             * C += exp(-tau) a'_k rgb, the compensated sum of tau_k; none
             * where every lane's sample is transparent. */
            if (lanes_any(act)) {
                float aq[LANES_W], tq[LANES_W], cq[LANES_W], wq[LANES_W];
                int on[LANES_W];
                lanes_store(a, aq); lanes_store(tau, tq); lanes_store(comp, cq);
                lanes_store(act, on);
#pragma clang loop unroll(disable) vectorize(enable)
                for (int q = 0; q < LANES_W; ++q) {      /* vectorised, as render_spans' */
                    float tk = view_step(aq[q], cam.r_view);    /* optical depth, MODEL.md 2 */
                    wq[q] = exp_neg(-tq[q]) * -expm1_neg(-tk); /* exp(-tau) a'_k */
                    kahan_lane(&tq[q], &cq[q], tk, on[q]);
                }
                floatL w = lanes_loadf(wq);
                C.x = select(C.x, C.x + w * rgb.x, act);
                C.y = select(C.y, C.y + w * rgb.y, act);
                C.z = select(C.z, C.z + w * rgb.z, act);
                tau = lanes_loadf(tq);
                comp = lanes_loadf(cq);
                live &= ~(act & (tau > ERT_TAU));
            }
#endif
        }
        k = next;
        live &= k <= kend;
    }
    float res[4][LANES_W];
    lanes_store(C.x, res[0]); lanes_store(C.y, res[1]); lanes_store(C.z, res[2]);
#ifdef COUNT_SAMPLES
    lanes_store(convert_floatL(nsamp), res[3]);   /* a counting build only */
#elif defined(TF_TABLE)
    lanes_store(1.0f - T, res[3]);
#else
    lanes_store(tau, res[3]);
    for (int r = 0; r < LANES_W; ++r) res[3][r] = -expm1_neg(-res[3][r]);   /* ray_acc_result */
#endif
    for (int r = 0; r < LANES_W; ++r) {
        int2 q = lanes_pixel(qx, qy, r);
        if (q.x < cam.rect.z && q.y < cam.rect.w)
            out[q.y * cam.rect.z + q.x] = (float4)(res[0][r], res[1][r], res[2][r], res[3][r]);
    }
}
#endif
#endif

#if (SHADING == 0 || SHADING == 1 || SHADING == 3) && (defined(TF_TABLE) || defined(TF_POINTS))
/* render_spans: one ray per work item, as render, its samples taken in
 * spans of SPAN consecutive samples.  First every sample of the span (its
 * position, trilinear value, colour and opacity and, with shadows, its
 * shadow lookups) in loops of fixed length over scalars (common.h "one
 * span"), which the compiler vectorises along the ray (on PoCL's CPU device:
 * AVX2/AVX-512 gathers, eight samples per instruction); then the span is
 * composited front to back in order (MODEL.md 3).  The same samples, values
 * and arithmetic as render, so the same image to the bit on one device
 * (tests/test_lanes.py); what differs is which samples are computed and then
 * not used (the span's tail past the owned run's end or past early
 * termination) and where empty space is checked: the macrocell of a span's
 * first sample, whenever that sample lies past the occupied macrocell last
 * seen (skip_sample).  A span may run on into an empty macrocell, whose
 * samples are transparent (fetching is never wrong).  Built for the modes
 * none, shadow and phong, with the view table (TF_TABLE) or the exact
 * function (its number of points TF_POINTS fixed at build time: a scene with
 * another number builds another program); blocks of fewer than 2^31 held
 * vertices (32-bit cell indices, render/__init__.py). */
#ifndef SPAN
#define SPAN 16
#endif
#if SHADING == 1
#define span_rgb(Q_) \
    ((float3)(cr[Q_], cg[Q_], cb[Q_]) * (cam.ambient + (1.0f - cam.ambient) * S[Q_]))
#elif SHADING == 3
#define span_rgb(Q_) ((float3)(sr[Q_], sg[Q_], sb[Q_]))   /* shaded below */
#else
#define span_rgb(Q_) ((float3)(cr[Q_], cg[Q_], cb[Q_]))
#endif
#if RENDER_KERNEL == 0 || RENDER_KERNEL == 3
__kernel void render_spans(RENDER_PARAMS)
{
    int px = get_global_id(0), py = get_global_id(1);
    if (px >= cam.rect.z || py >= cam.rect.w) return;
    float3 dir, o = cam.eye.xyz;
    int k0, k1;
    float4 result = (float4)(0.0f);
    skip_t sk = {occ, mdim};
    if (view_run(&v, &sk, &cam, px, py, &dir, &k0, &k1)) {
        skip_state_t skip = skip_start(&v, o, dir, cam.step, &sk);
        ray_acc_t acc = ray_acc_init();
        span_ray_t ray = span_ray(&v, o, dir, cam.step);
        SPAN_TF_POINTS(P, tf_pts);               /* the points, private: registers */
#if SHADING == 1
        size_t n = (size_t)sgrid.res.x * sgrid.res.y * sgrid.res.z;
#endif
#ifdef COUNT_SAMPLES
        int nsamp = 0;                           /* miniapp-bench: samples taken */
#endif
        int done = 0;
        for (int k = k0, next = k0; k <= k1 && !done; k = next) {
            next = k + 1;
            if (sk.occ != 0 && k > skip.full_end) {   /* past the occupied macrocell */
                skip.on = 1;
                float3 g = world_to_index(&v, ray_point(o, dir, k, cam.step));
                if (skip_sample(&skip, &sk, &v, g, o, dir, cam.step, k, &next)) continue;
            }
            int kend = min(k1, k + SPAN - 1);
            int m = kend - k + 1;                /* the span's samples */
            next = kend + 1;
            float val[SPAN], cr[SPAN], cg[SPAN], cb[SPAN], ca[SPAN];
#if SHADING == 1
            float sx[SPAN], sy[SPAN], sz[SPAN], S[SPAN];
#elif SHADING == 3
            float sx[SPAN], sy[SPAN], sz[SPAN], nx[SPAN], ny[SPAN], nz[SPAN];
#endif
            int nan_any = 0;
            for (int q = 0; q < SPAN; ++q) {     /* the span's values: vectorised */
                float gx, gy, gz;
                span_index(&ray, min(k + q, kend), &gx, &gy, &gz);
                float s = span_sample(vol, &v, gx, gy, gz);
                val[q] = s;
                nan_any |= isnan(s);
#if SHADING == 1
                span_point(&ray, min(k + q, kend), &sx[q], &sy[q], &sz[q]);
                S[q] = 0.0f;
#elif SHADING == 3
                span_point(&ray, min(k + q, kend), &sx[q], &sy[q], &sz[q]);
#endif
            }
#ifndef TF_TABLE
            float tk[SPAN], ak[SPAN];
#endif
            /* The span's opacities first, each with the operations that give
             * it in the full lookup (span_light_w, span_tf_alpha): a span
             * whose samples are all transparent reads no colour.  The
             * lookups in loops of their own, after the span's fetches: a
             * lookup waits for its value, and in one loop with the fetches
             * that wait held back the next samples' fetches (measured 1.2x
             * faster apart, docs/performance.md 2). */
            for (int q = 0; q < SPAN; ++q)       /* vectorised */
                ca[q] = span_light_w(VIEW_TABLE, P, &tf, val[q]);
            /* A span whose samples are all transparent adds +0 to C and
             * leaves T (tau) as it is: the same bits without its colours,
             * shadow lookups, gradients, shading and composite (compute only
             * what the scene needs; docs/performance.md 2).  Part of
             * render.skip_empty (sk.occ != 0), as the macrocells are: off,
             * every span does all its work.  A NaN value may be opaque by
             * the exact rule below, so such a span goes on. */
            int visible = nan_any || sk.occ == 0;
            for (int q = 0; q < SPAN; ++q) visible |= ca[q] > 0.0f;
            if (!visible) {
#ifdef COUNT_SAMPLES
                nsamp += m;                      /* fetched and classified: taken */
#endif
                continue;
            }
            /* the colours (tf_lookup, MODEL.md 2); the opacity again, unused */
            for (int q = 0; q < SPAN; ++q) {     /* vectorised */
                float unused;
#ifdef TF_TABLE
                span_view_sample(VIEW_TABLE, &tf, val[q], &cr[q], &cg[q], &cb[q], &unused);
#else
                span_tf_lookup(P, &tf, val[q], &cr[q], &cg[q], &cb[q], &unused);
#endif
            }
#ifndef TF_TABLE
            for (int q = 0; q < SPAN; ++q) {     /* vectorised */
                tk[q] = view_step(ca[q], cam.r_view);   /* optical depth, MODEL.md 2 */
                ak[q] = -expm1_neg(-tk[q]);              /* a'_k */
            }
#endif
#if SHADING == 3
            for (int q = 0; q < SPAN; ++q) {     /* the gradients: vectorised */
                float gx, gy, gz;
                span_index(&ray, min(k + q, kend), &gx, &gy, &gz);
                span_gradient(vol, &v, ph.spacing.xyz, gx, gy, gz, &nx[q], &ny[q], &nz[q]);
                nan_any |= isnan(nx[q]) | isnan(ny[q]) | isnan(nz[q]);
            }
#endif
            if (nan_any) {                       /* rare: the exact rule (sample_volume) */
                for (int q = 0; q < m; ++q) {
#if SHADING == 3
                    if (isnan(nx[q]) || isnan(ny[q]) || isnan(nz[q])) {   /* gradient_at's rule */
                        cell_t cell = cell_at(&v, world_to_index(
                            &v, ray_point(o, dir, k + q, cam.step)));
                        float3 n3 = gradient_at(vol, &v, ph.spacing.xyz, &cell);
                        nx[q] = n3.x; ny[q] = n3.y; nz[q] = n3.z;
                    }
#endif
                    if (isnan(val[q])) {
                        float3 g = world_to_index(&v, ray_point(o, dir, k + q, cam.step));
                        float4 c = view_sample(tf_pts, VIEW_TABLE, &tf, sample_volume(vol, &v, g));
                        cr[q] = c.x; cg[q] = c.y; cb[q] = c.z; ca[q] = c.w;
#ifndef TF_TABLE
                        tk[q] = view_step(c.w, cam.r_view);
                        ak[q] = -expm1_neg(-tk[q]);
#endif
                    }
                }
            }
#if SHADING == 1
            for (int l = 0; l < nlights; ++l) {  /* MODEL.md 4-6, as render */
                float in = lights[l].intensity;
                __global const float *grid = shadow + l * n;
                for (int q = 0; q < SPAN; ++q)   /* vectorised */
                    S[q] += in * span_shadow_lookup(grid, sgrid.res, sgrid.lo.xyz, sgrid.hi.xyz,
                                                    sx[q], sy[q], sz[q]);
            }
            /* render reads no shadow for a transparent sample, and a vertex
             * no visible sample reads may be NaN (shadow.skip_hidden): 0 here,
             * so the transparent samples' rgb stays finite (below). */
            for (int q = 0; q < SPAN; ++q)       /* vectorised */
                S[q] = ca[q] > 0.0f ? S[q] : 0.0f;
#elif SHADING == 3
            /* render's phong, sample by sample: the unit normal, each light's
             * terms in order, the shaded colour; 0 for a transparent sample,
             * which render does not shade (its terms may not be finite). */
            float dif[SPAN], spc[SPAN], sr[SPAN], sg[SPAN], sb[SPAN];
            int lit[SPAN];
            phong_normals(SPAN, nx, ny, nz, lit, dif, spc);
            for (int l = 0; l < nlights; ++l) {
                light_t light = lights[l];
                for (int q = 0; q < SPAN; ++q)   /* vectorised */
                    phong_terms(&light, sx[q], sy[q], sz[q], nx[q], ny[q], nz[q], -dir.x, -dir.y,
                                -dir.z, ph.shininess, &dif[q], &spc[q]);
            }
            for (int q = 0; q < SPAN; ++q) {     /* vectorised */
                float shade = cam.ambient + ph.diffuse * dif[q], add = ph.specular * spc[q];
                int on = ca[q] > 0.0f, full = on && lit[q];
                sr[q] = full ? cr[q] * shade + add : (on ? cr[q] * cam.ambient : 0.0f);
                sg[q] = full ? cg[q] * shade + add : (on ? cg[q] * cam.ambient : 0.0f);
                sb[q] = full ? cb[q] * shade + add : (on ? cb[q] * cam.ambient : 0.0f);
            }
#endif
#ifdef TF_TABLE
            /* ray_acc_add over the whole span without a branch: a' = 0 (a
             * transparent sample, or one past the span's end) adds (T 0) rgb
             * = +0 to C and leaves T (1 - 0) = T, the same bits (rgb is
             * finite).  T only falls, so the span ends the ray iff T ends
             * below T_stop; then the span is composited again from the saved
             * state, stopping at the sample that ends it, as render does. */
            ray_acc_t before = acc;
#pragma unroll
            for (int q = 0; q < SPAN; ++q)
                ray_acc_add(&acc, q < m ? view_step(ca[q], cam.r_view) : 0.0f, span_rgb(q));
#ifdef COUNT_SAMPLES
            nsamp += m;
#endif
            if (acc.T < acc.T_stop) {            /* the ray ends in this span */
                acc = before;
#ifdef COUNT_SAMPLES
                nsamp -= m;
#endif
                for (int q = 0; q < m; ++q) {
#ifdef COUNT_SAMPLES
                    ++nsamp;
#endif
                    if (ray_acc_add(&acc, view_step(ca[q], cam.r_view), span_rgb(q))) break;
                }
                done = 1;
            }
#else
            /* ray_acc_add in three passes: the compensated optical depth in
             * front of each opaque sample in order (transparent ones add
             * nothing, as render skips them), then exp(-tau) a'_k for the span
             * (vectorised), then C += that rgb in order: the same operations
             * on the same values as ray_acc_add, sample by sample. */
            float front[SPAN];
            int stop = m;
            for (int q = 0; q < SPAN; ++q) front[q] = INFINITY;   /* exp(-inf) = 0: adds +0 */
            for (int q = 0; q < m; ++q) {
                if (!(ca[q] > 0.0f)) continue;   /* transparent */
                front[q] = acc.tau;
                kahan_add(&acc.tau, &acc.comp, tk[q]);
                if (acc.tau > ERT_TAU) { stop = q + 1; done = 1; break; }
            }
            float w[SPAN];
            for (int q = 0; q < SPAN; ++q)       /* vectorised */
                w[q] = exp_neg(-front[q]) * ak[q];
            for (int q = 0; q < stop; ++q) acc.C += w[q] * span_rgb(q);
#ifdef COUNT_SAMPLES
            nsamp += stop;
#endif
#endif
        }
        result = ray_acc_result(&acc);
#ifdef COUNT_SAMPLES
        result.w = (float)nsamp;                 /* a counting build only */
#endif
    }
    out[py * cam.rect.z + px] = result;
}
#endif
#endif
