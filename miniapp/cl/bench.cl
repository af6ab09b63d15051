/* The device's ceilings for miniapp-bench (drivers/bench.py): what the
 * kernels' work costs at the least on this device.
 *
 * stream_copy: out = in over n float4s (streaming bandwidth).
 * fetch_march: the render kernel's rays (same camera, clip and sample
 * positions, cl/render.cl), every sample a trilinear fetch and nothing else
 * (no transfer function, shading, compositing, ownership or skipping); out
 * holds the sum (so the fetches are not optimised away) and the number of
 * samples taken per pixel.
 * fetch_light, fetch_light_spans: the same for the local phase's light rays
 * (cl/shadow_local.cl, the march): every light's ray to every shadow-grid
 * vertex, the samples ray_depth would take without skipping or stopping,
 * each a trilinear fetch; out per vertex the sum and the number of samples
 * over the lights. */
#include "common.h"

__kernel void stream_copy(__global const float4 *in, __global float4 *out, int n)
{
    int i = get_global_id(0);
    if (i < n) out[i] = in[i];
}

/* spin: arithmetic alone, no memory traffic (ceilings.py warm_up): a
 * dependent chain of n multiply-adds per work item, converging to 1000
 * from any start >= 0; out[0] is written only if x is not positive (never:
 * the write keeps the loop from being optimised away).  It keeps the compute units
 * busy, so that a timed phase after it does not run on a processor that
 * has just been idle (reports/performance/README.md, ninth session). */
__kernel void spin(__global float *out, int n)
{
    float x = (float)get_global_id(0);
    for (int i = 0; i < n; ++i) x = mad(x, 0.999f, 1.0f);
    if (!(x > 0.0f)) out[0] = x;
}

/* Pixel (px, py)'s view ray (MODEL.md 3) and its samples k0 .. k1 inside
 * the owned box (no slack and no ownership test: a ceiling, not a render);
 * 0 if the ray misses. */
inline int fetch_run(const volume_t *v, const camera_t *cam, int px, int py, float3 *dir,
                     int *k0, int *k1)
{
    *dir = pixel_ray(cam, cam->rect.x + px, cam->rect.y + py);
    float3 lo, hi;
    owned_box(v, &lo, &hi);
    float t0, t1;
    if (!(clip_ray(cam->eye.xyz, *dir, lo, hi, &t0, &t1) && t1 >= 0.0f)) return 0;
    *k0 = max(0, (int)ceil(fmax(t0, 0.0f) / cam->step));
    *k1 = (int)floor(t1 / cam->step);
    return 1;
}

__kernel void fetch_march(__global const float *vol, volume_t v, camera_t cam,
                          __global float2 *out)
{
    int px = get_global_id(0), py = get_global_id(1);
    if (px >= cam.rect.z || py >= cam.rect.w) return;
    float3 dir, o = cam.eye.xyz;
    float sum = 0.0f;
    int n = 0, k0, k1;
    if (fetch_run(&v, &cam, px, py, &dir, &k0, &k1)) {
        for (int k = k0; k <= k1; ++k) {
            sum += sample_volume(vol, &v, world_to_index(&v, ray_point(o, dir, k, cam.step)));
            ++n;
        }
    }
    out[py * cam.rect.z + px] = (float2)(sum, (float)n);
}

/* fetch_lanes: the same march, LANES_W rays per work item (render_lanes'
 * block of pixels, lanes_pixel) in floatL lanes, one lane
 * per ray: SIMD across rays, which PoCL does not find in the one-ray loop.
 * The same samples (the same k range per ray), fetched by render_lanes' own
 * sample_volume_lanes; out as fetch_march.  It says how far the render
 * loops are from this device's limit (docs/performance.md 2).  Built with
 * READS, the ceiling of what a mode's render_lanes reads besides, in its
 * shape (fetch_reads_shadow's and fetch_reads_phong's lanes form): READS 1
 * each light's shadow-grid lookup (shadow_lookup_lanes), READS 2 the
 * gradient (phong_lanes' span_gradient_with on the sample's corners), every
 * sample's; the sum holds them too. */
#ifndef READS
#define READS 0
#endif
#if READS == 1
#define READS_ARGS __global const float *shadow, grid_t sgrid, int nlights,
#elif READS == 2
#define READS_ARGS float4 spacing,
#else
#define READS_ARGS
#endif
__kernel void fetch_lanes(__global const float *vol, volume_t v, camera_t cam, READS_ARGS
                          __global float2 *out)
{
    int qx = get_global_id(0), qy = get_global_id(1);
    if (lanes_pixel(qx, qy, 0).x >= cam.rect.z || lanes_pixel(qx, qy, 0).y >= cam.rect.w) return;
    float d[3][LANES_W];
    int k0[LANES_W], k1[LANES_W];
    for (int r = 0; r < LANES_W; ++r) {          /* each lane's ray, as fetch_march */
        float3 dir;
        int2 q = lanes_pixel(qx, qy, r);
        if (!fetch_run(&v, &cam, min(q.x, cam.rect.z - 1), min(q.y, cam.rect.w - 1), &dir,
                       &k0[r], &k1[r]) || q.x >= cam.rect.z || q.y >= cam.rect.w) {
            k0[r] = 1; k1[r] = 0;                /* no samples */
        }
        d[0][r] = dir.x; d[1][r] = dir.y; d[2][r] = dir.z;
    }
    intL a = lanes_loadi(k0), b = lanes_loadi(k1);
    floatL dx = lanes_loadf(d[0]), dy = lanes_loadf(d[1]), dz = lanes_loadf(d[2]);
    lanes3_t dir = {dx, dy, dz}, dg = lanes_index_step(&v, dir, cam.step);
    floatL sum = 0.0f;
    intL n = 0;
    int kmin = k0[0], kmax = k1[0];
    for (int r = 1; r < LANES_W; ++r) { kmin = min(kmin, k0[r]); kmax = max(kmax, k1[r]); }
#if READS == 1
    size_t ng = (size_t)sgrid.res.x * sgrid.res.y * sgrid.res.z;   /* a light's grid */
#endif
    for (int k = kmin; k <= kmax; ++k) {
        intL on = (intL)(k) >= a & (intL)(k) <= b;
        floatL t = (float)k * cam.step;
        lanes3_t p = {cam.eye.x + t * dx, cam.eye.y + t * dy, cam.eye.z + t * dz};
        lanes3_t g = lanes_index(&v, p);
        prefetch_cells_lanes(vol, &v, g, dg);   /* as render_lanes */
        floatL corners[8];
        floatL val = sample_volume_lanes_at(vol, &v, g, corners);   /* render_lanes' fetch */
#if READS == 1
        /* the first light outside the loop, as render_lanes (with the loop
         * alone this ceiling was 1.25x slower) */
        val += shadow_lookup_lanes(shadow, sgrid.res, sgrid.lo.xyz, sgrid.hi.xyz, p);
        for (int l = 1; l < nlights; ++l)
            val += shadow_lookup_lanes(shadow + l * ng, sgrid.res, sgrid.lo.xyz, sgrid.hi.xyz, p);
#elif READS == 2
        {                                        /* phong_lanes' gradients */
            float nx[LANES_W], ny[LANES_W], nz[LANES_W];
            gradient_lanes(vol, &v, spacing.xyz, g, corners, on, nx, ny, nz);
            val += lanes_loadf(nx) + lanes_loadf(ny) + lanes_loadf(nz);
        }
#endif
        sum += select((floatL)(0.0f), val, on);
        n -= on;                                 /* a true lane is -1 */
    }
    float sl[LANES_W], nl[LANES_W];
    lanes_store(sum, sl);
    lanes_store(convert_floatL(n), nl);
    for (int r = 0; r < LANES_W; ++r) {
        int2 q = lanes_pixel(qx, qy, r);
        if (q.x < cam.rect.z && q.y < cam.rect.w)
            out[q.y * cam.rect.z + q.x] = (float2)(sl[r], nl[r]);
    }
}

/* The values of samples k0 .. k1 of `ray`, summed span by span, `span`
 * samples a span (a constant where this is inlined, at most 32) in loops
 * over scalars that the compiler vectorises along the ray, as the render's
 * and the march's loops in spans (common.h "one span"). */
inline float span_run_sum(__global const float *vol, const volume_t *v, const span_ray_t *ray,
                          int k0, int k1, int span)
{
    float sum = 0.0f;
    for (int k = k0; k <= k1; k += span) {
        int kend = min(k1, k + span - 1);
        float val[32];
        for (int q = 0; q < span; ++q) {         /* vectorised */
            float gx, gy, gz;
            span_index(ray, min(k + q, kend), &gx, &gy, &gz);
            val[q] = k + q <= kend ? span_sample(vol, v, gx, gy, gz) : 0.0f;
        }
        float s = 0.0f;
        for (int q = 0; q < span; ++q) s += val[q];
        sum += s;
    }
    return sum;
}

/* fetch_spans: fetch_march's rays and samples, taken in spans of SPAN
 * consecutive samples through render_spans' scalar functions: the fetch
 * ceiling of render_spans.  Each span's sum is added in order; out as
 * fetch_march. */
#ifndef SPAN
#define SPAN 16
#endif
__kernel void fetch_spans(__global const float *vol, volume_t v, camera_t cam,
                          __global float2 *out)
{
    int px = get_global_id(0), py = get_global_id(1);
    if (px >= cam.rect.z || py >= cam.rect.w) return;
    float3 dir, o = cam.eye.xyz;
    float sum = 0.0f;
    int n = 0, k0, k1;
    if (fetch_run(&v, &cam, px, py, &dir, &k0, &k1)) {
        span_ray_t ray = span_ray(&v, o, dir, cam.step);
        sum = span_run_sum(vol, &v, &ray, k0, k1, SPAN);
        n = max(k1 - k0 + 1, 0);
    }
    out[py * cam.rect.z + px] = (float2)(sum, (float)n);
}

/* Light l's ray to vertex x (the march's: light_ray, then light_run's owned
 * samples, no occupied box: k0 .. k1 with k step < dist); 0 if it has none. */
inline int fetch_light_run(const volume_t *v, const light_t *l, float3 x, float3 *o,
                           float3 *dir, float *dist, int *k0, int *k1)
{
    skip_t none = {0, (int4)(1)};
    if (!light_ray(l, x, o, dir, dist)) return 0;
    if (!light_run(v, &none, *o, *dir, *dist, l->step, k0, k1)) return 0;
    while (*k1 >= *k0 && !((float)*k1 * l->step < *dist)) --*k1;
    return *k1 >= *k0;
}

/* fetch_light in spans of LIGHT_SPAN samples (the march's SPAN_DEPTH on a
 * CPU device, kernels.py), vectorised along the ray as ray_depth in spans. */
#ifndef LIGHT_SPAN
#define LIGHT_SPAN 32
#endif
#if LIGHT_SPAN > 32 || SPAN > 32
#error "span_run_sum holds at most 32 samples a span"
#endif

/* The light ceilings' work item: every light's ray to grid vertex (i, j,
 * kz), its samples fetched one at a time or in spans; (sum, samples). */
inline void fetch_light_vertex(__global const float *vol, const volume_t *v,
                               __constant const light_t *lights, int nlights,
                               const grid_t *grid, __global float2 *out, int spans)
{
    int i = get_global_id(0), j = get_global_id(1), kz = get_global_id(2);
    if (i >= grid->res.x || j >= grid->res.y || kz >= grid->res.z) return;
    float3 x = shadow_vertex(grid, i, j, kz), o, dir;
    float sum = 0.0f, dist;
    int n = 0, k0, k1;
    for (int l = 0; l < nlights; ++l) {
        light_t light = lights[l];
        if (!fetch_light_run(v, &light, x, &o, &dir, &dist, &k0, &k1)) continue;
        if (spans) {
            span_ray_t ray = span_ray(v, o, dir, light.step);
            sum += span_run_sum(vol, v, &ray, k0, k1, LIGHT_SPAN);
        } else {
            for (int k = k0; k <= k1; ++k)
                sum += sample_volume(vol, v, world_to_index(v, ray_point(o, dir, k, light.step)));
        }
        n += k1 - k0 + 1;
    }
    out[i + grid->res.x * (j + grid->res.y * (size_t)kz)] = (float2)(sum, (float)n);
}

__kernel void fetch_light(__global const float *vol, volume_t v, __constant const light_t *lights,
                          int nlights, grid_t grid, __global float2 *out)
{
    fetch_light_vertex(vol, &v, lights, nlights, &grid, out, 0);
}

__kernel void fetch_light_spans(__global const float *vol, volume_t v,
                                __constant const light_t *lights, int nlights, grid_t grid,
                                __global float2 *out)
{
    fetch_light_vertex(vol, &v, lights, nlights, &grid, out, 1);
}

/* fetch_reads_shadow, fetch_reads_phong: fetch_march's rays and samples,
 * each sample's value and what the mode's render must read besides, and
 * nothing else (no transfer function, shading, compositing, ownership or
 * skipping): `shadow` each light's trilinear lookup in its grid
 * (shadow_lookup), `phong` the trilinear gradient (gradient_at, 32 vertices
 * of the volume).  The ceiling of a mode's reads, in the shape of its render
 * kernel: READ_SPANS 1 render_spans' (spans of SPAN, vectorised along the
 * ray), else one sample at a time.  out as fetch_march, the sum over the
 * value and the reads. */
#ifndef READ_SPANS
#define READ_SPANS 0
#endif
/* A reads ceiling's work item: pixel (px, py) of the camera's rectangle,
 * its view ray and samples k0 .. k1 (none: k1 < k0); 0 outside it. */
inline int read_ray(const volume_t *v, const camera_t *cam, float3 *dir, int *k0, int *k1)
{
    int px = get_global_id(0), py = get_global_id(1);
    if (px >= cam->rect.z || py >= cam->rect.w) return 0;
    if (!fetch_run(v, cam, px, py, dir, k0, k1)) { *k0 = 0; *k1 = -1; }
    return 1;
}
#define READ_OUT(CAM_) out[get_global_id(1) * (CAM_).rect.z + get_global_id(0)]

__kernel void fetch_reads_shadow(__global const float *vol, volume_t v, camera_t cam,
                                 __global const float *shadow, grid_t sgrid, int nlights,
                                 __global float2 *out)
{
    float3 dir, o = cam.eye.xyz;
    float sum = 0.0f;
    int n = 0, k0, k1;
    if (!read_ray(&v, &cam, &dir, &k0, &k1)) return;
    span_ray_t ray = span_ray(&v, o, dir, cam.step);
    size_t ng = (size_t)sgrid.res.x * sgrid.res.y * sgrid.res.z;
    for (int k = k0; k <= k1; k += READ_SPANS ? SPAN : 1) {
#if READ_SPANS
        int kend = min(k1, k + SPAN - 1);
        float val[SPAN], sx[SPAN], sy[SPAN], sz[SPAN], S[SPAN];
        for (int q = 0; q < SPAN; ++q) {         /* vectorised */
            float gx, gy, gz;
            span_index(&ray, min(k + q, kend), &gx, &gy, &gz);
            val[q] = span_sample(vol, &v, gx, gy, gz);
            span_point(&ray, min(k + q, kend), &sx[q], &sy[q], &sz[q]);
            S[q] = 0.0f;
        }
        for (int l = 0; l < nlights; ++l)
            for (int q = 0; q < SPAN; ++q)       /* vectorised */
                S[q] += span_shadow_lookup(shadow + l * ng, sgrid.res, sgrid.lo.xyz,
                                           sgrid.hi.xyz, sx[q], sy[q], sz[q]);
        float s = 0.0f;
        for (int q = 0; q < SPAN; ++q) s += k + q <= kend ? val[q] + S[q] : 0.0f;
        sum += s;
        n += kend - k + 1;
#else
        float3 p = ray_point(o, dir, k, cam.step);
        float s = sample_volume(vol, &v, world_to_index(&v, p));
        for (int l = 0; l < nlights; ++l)
            s += shadow_lookup(shadow + l * ng, sgrid.res, sgrid.lo.xyz, sgrid.hi.xyz, p);
        sum += s;
        ++n;
#endif
    }
    READ_OUT(cam) = (float2)(sum, (float)n);
}

__kernel void fetch_reads_phong(__global const float *vol, volume_t v, camera_t cam,
                                float4 spacing, __global float2 *out)
{
    float3 dir, o = cam.eye.xyz;
    float sum = 0.0f;
    int n = 0, k0, k1;
    if (!read_ray(&v, &cam, &dir, &k0, &k1)) return;
    span_ray_t ray = span_ray(&v, o, dir, cam.step);
    for (int k = k0; k <= k1; k += READ_SPANS ? SPAN : 1) {
#if READ_SPANS
        int kend = min(k1, k + SPAN - 1);
        float val[SPAN], nx[SPAN], ny[SPAN], nz[SPAN];
        for (int q = 0; q < SPAN; ++q) {         /* vectorised */
            float gx, gy, gz;
            span_index(&ray, min(k + q, kend), &gx, &gy, &gz);
            val[q] = span_sample(vol, &v, gx, gy, gz);
        }
        for (int q = 0; q < SPAN; ++q) {         /* vectorised, as render_spans */
            float gx, gy, gz;
            span_index(&ray, min(k + q, kend), &gx, &gy, &gz);
            span_gradient(vol, &v, spacing.xyz, gx, gy, gz, &nx[q], &ny[q], &nz[q]);
        }
        float s = 0.0f;
        for (int q = 0; q < SPAN; ++q) s += k + q <= kend ? val[q] + nx[q] + ny[q] + nz[q] : 0.0f;
        sum += s;
        n += kend - k + 1;
#else
        float3 g = world_to_index(&v, ray_point(o, dir, k, cam.step));
        cell_t cell = cell_at(&v, g);
        float3 gr = gradient_at(vol, &v, spacing.xyz, &cell);
        sum += sample_volume(vol, &v, g) + gr.x + gr.y + gr.z;
        ++n;
#endif
    }
    READ_OUT(cam) = (float2)(sum, (float)n);
}
