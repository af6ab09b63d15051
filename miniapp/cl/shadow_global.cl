/* Global shadow volume generation (paper 3.2.3, MODEL.md 6): every vertex of
 * this rank's shadow grid takes, for each other domain its light ray
 * crosses, that domain's local transmittance interpolated on the face where
 * the ray leaves it towards the vertex.  Transmittances along one ray
 * multiply, so the order of the factors does not matter.
 *
 * TRAVERSAL 0 (all-domains, the paper): test the ray against every domain.
 * TRAVERSAL 1 (block-walk): step through the block grid from the vertex
 * towards the light, visiting only the domains on the ray (about P^(1/3)).
 *
 * Every light in one launch: grid l of `transmittance` at l L W H, light l's
 * face offsets at face_off + 6 P l.
 *
 * Per domain d: bounds[6d .. 6d+5] = lo.xyz, hi.xyz; face_off[6d + f] the
 * offset of face f in `faces` (-1: not sent); faces f = 2 axis + side
 * (side 1: the upper face).  A face normal to x is W x H values (y fastest),
 * normal to y L x H (x fastest), normal to z L x W (x fastest). */
#include "common.h"

#ifndef TRAVERSAL
#define TRAVERSAL 0
#endif

/* Face `axis` of a domain [lo, hi] (its values at faces + off, layout as
 * above), bilinearly interpolated at the point q on it. */
inline float face_value(__global const float *faces, int off, int4 sres, int axis,
                        float3 lo, float3 hi, float3 q)
{
    float3 f = clamp((q - lo) / (hi - lo), 0.0f, 1.0f);
    float ff[3] = {f.x, f.y, f.z};
    int rr[3] = {sres.x, sres.y, sres.z};
    int u = axis == 0 ? 1 : 0, v = axis == 2 ? 1 : 2;   /* the face's two axes */
    int nu = rr[u], nv = rr[v];
    float pu = ff[u] * (float)(nu - 1), pv = ff[v] * (float)(nv - 1);
    int iu = clamp((int)floor(pu), 0, nu - 2), iv = clamp((int)floor(pv), 0, nv - 2);
    float fu = clamp(pu - (float)iu, 0.0f, 1.0f), fv = clamp(pv - (float)iv, 0.0f, 1.0f);
    __global const float *F = faces + off;
    float c0 = LERP(F[iu + nu * iv], F[iu + 1 + nu * iv], fu);
    float c1 = LERP(F[iu + nu * (iv + 1)], F[iu + 1 + nu * (iv + 1)], fu);
    return LERP(c0, c1, fv);
}

/* Coordinate xa on the plane of a domain's face (the domain [lo, hi] on
 * that axis), within the slack of its float32 rounding. */
inline int on_face_plane(float xa, float plane, float lo, float hi)
{
    return fabs(xa - plane) <= 1e-6f * (fabs(plane) + (hi - lo));
}

/* x in the closed box [lo, hi], within the slack of the plane tests below. */
inline int on_closed_box(float3 x, float3 lo, float3 hi)
{
    float3 slack = 1e-6f * (fabs(lo) + fabs(hi) + (hi - lo));
    return all(x >= lo - slack) && all(x <= hi + slack);
}

/* Domain d's factor for the segment light -> x (= light + dist dir): d's
 * local transmittance where the segment leaves d, read on that exit face;
 * 1.0f if the segment does not cross d over a positive length, or if no
 * face it needs was sent (then d holds none of the segment's samples).
 *
 * Where x lies on d's boundary (d and this domain share a face, edge or
 * corner there) the exit is x itself or lies beyond it:
 *  - the ray crosses into d at x: d is behind x, factor 1;
 *  - the ray runs in a plane of d's faces (dir[a] == 0, the light in that
 *    plane too): the plane's samples belong to d only if it is d's lower
 *    face (MODEL.md 3: lower faces belong to the block), and then d's
 *    samples before x are d's local T at x, read on that face, at x. */
inline float domain_factor(__global const float *bounds, __global const int *face_off,
                           __global const float *faces, int4 sres, int d,
                           float3 light, float3 dir, float dist, float3 x)
{
    float3 lo = vload3(0, bounds + 6 * d), hi = vload3(0, bounds + 6 * d + 3);
    float oo[3] = {light.x, light.y, light.z}, dd[3] = {dir.x, dir.y, dir.z};
    float ll[3] = {lo.x, lo.y, lo.z}, hh[3] = {hi.x, hi.y, hi.z};
    float xx[3] = {x.x, x.y, x.z};
    /* x on d's closed box (then a vertex of d's shadow grid too: neighbouring
     * domains' face vertices coincide to the bit): d's samples before x are
     * d's local T at x, whatever the ray's direction.  d marched this very
     * ray (light_ray of the same x) over exactly the samples it owns, and
     * they form one run ending at x (d is convex).  Read it at x on any sent
     * face of d whose plane holds x.  This includes a ray that enters d at x:
     * where it grazes d's entry face (|dir[a]| = 1e-4), float32 puts its last
     * samples before x (1e-7 off the plane in float64) on the face, and they
     * are d's (MODEL.md 3); the ill-conditioned t0 then decided by rounding
     * whether d's factor (one sample's 1 - a') was kept (docs/numerics.md 5).
     * With no such face sent (exit-faces), the geometry below decides. */
    if (on_closed_box(x, lo, hi))
        for (int a = 0; a < 3; ++a)
            for (int s = 0; s < 2; ++s) {
                float plane = s ? hh[a] : ll[a];
                if (!on_face_plane(xx[a], plane, ll[a], hh[a])) continue;
                int o = face_off[6 * d + 2 * a + s];
                if (o >= 0) return face_value(faces, o, sres, a, lo, hi, x);
            }
    float t0, t1;
    if (!clip_ray(light, dir, lo, hi, &t0, &t1)) return 1.0f;
    float a0 = fmax(t0, 0.0f), a1 = fmin(t1, dist);
    if (!(a1 > a0)) return 1.0f;
    /* Rounding slack on the t's (a few ulps of the distances involved). */
    float tol = 1e-5f * (dist + length(hi - lo));
    if (t1 <= dist + tol) {
        /* The exit axis: the slab whose far plane is reached at t1.  Through
         * an edge or a corner several are (up to rounding), and their faces
         * hold the same values there: take one whose face was sent
         * (exit-faces sends no face on the volume's bound). */
        int axis = -1, off = -1;
        float best = INFINITY;
        for (int a = 0; a < 3; ++a) {
            if (fabs(dd[a]) < FLT_MIN) continue;          /* as clip_ray: parallel */
            int s = dd[a] > 0.0f;
            int o = face_off[6 * d + 2 * a + s];
            if (o < 0) continue;
            /* Same arithmetic as clip_ray: the true exit axis gives t1 exactly. */
            float gap = fabs(((s ? hh[a] : ll[a]) - oo[a]) * (1.0f / dd[a]) - t1);
            if (gap <= tol && gap < best) { best = gap; axis = a; off = o; }
        }
        if (axis >= 0) return face_value(faces, off, sres, axis, lo, hi, light + t1 * dir);
        /* No sent face at t1 and t1 short of x: the segment leaves d before
         * x, unless x is on d's closed box and t1 is the rounding of a
         * grazing exit through a face on the volume's bound (exit-faces
         * sends none; a light 1e-3 off that face, its rays in a plane of d:
         * t1 moves by ulp(x) / 1e-3, and d's whole attenuation was dropped).
         * Then x is decided in space, below. */
        if (t1 < dist - tol && !on_closed_box(x, lo, hi)) return 1.0f;
    }
    /* The ray ends in d's closed box, so x (another block's vertex) is on
     * a face of d that the ray leaves d through: d's samples before x are
     * d's local T at x, on that face.  Tested in space, not by t: for a
     * ray that grazes the face (dir[a] small), t1 moves by ulp(x) / dir[a]
     * with the rounding of the light ray's start, far past tol (for a
     * directional light 1e-4 off a block face, t1 about 1e-2 past dist, and
     * a whole domain's attenuation was dropped: docs/numerics.md 5). */
    for (int a = 0; a < 3; ++a) {
        if (fabs(dd[a]) < FLT_MIN) continue;
        int s = dd[a] > 0.0f;
        float plane = s ? hh[a] : ll[a];
        if (!on_face_plane(xx[a], plane, ll[a], hh[a])) continue;
        int o = face_off[6 * d + 2 * a + s];
        if (o >= 0) return face_value(faces, o, sres, a, lo, hi, x);
    }
    /* x on d's boundary: only a ray in d's own (lower) face plane has d's samples. */
    for (int a = 0; a < 3; ++a) {
        if (!(fabs(dd[a]) < FLT_MIN) || oo[a] != ll[a]) continue;
        int o = face_off[6 * d + 2 * a];
        if (o >= 0) return face_value(faces, o, sres, a, lo, hi, x);
    }
    return 1.0f;
}

/* The product of the other domains' factors for the light ray o + s dir,
 * 0 <= s < dist, that ends at the vertex x of this rank's block (`me`). */
inline float global_factor(__global const float *bounds, __global const int *face_off,
                           __global const float *faces, int4 sres, int me, int ndomains,
                           int4 blocks, int4 me_index, __global const int *rank_of,
                           __global const float *planes,
                           float3 o, float3 dir, float dist, float3 x, float T)
{
#if TRAVERSAL == 0
    for (int d = 0; d < ndomains && T > 0.0f; ++d)
        if (d != me) T *= domain_factor(bounds, face_off, faces, sres, d, o, dir, dist, x);
#else
    /* Walk back from the vertex's block towards the light (Amanatides-Woo
     * over the block grid).  Axes that reach their plane at the same t step
     * together, so a ray through an edge or corner skips the blocks it only
     * touches, as the all-domains test does. */
    int c[3] = {me_index.x, me_index.y, me_index.z};
    int nb[3] = {blocks.x, blocks.y, blocks.z};
    float bd[3] = {-dir.x, -dir.y, -dir.z}, xo[3] = {x.x, x.y, x.z};
    int poff[3] = {0, blocks.x + 1, blocks.x + blocks.y + 2};
    /* A ray in the plane of this block's upper face (dir[a] == 0, the light
     * in that plane too): the plane's samples belong to the block above
     * (MODEL.md 3), this block holds none of them, so walk that column. */
    int shifted = 0;
    for (int a = 0; a < 3; ++a)
        if (fabs(bd[a]) < FLT_MIN && c[a] + 1 < nb[a] && xo[a] == planes[poff[a] + c[a] + 1]) {
            ++c[a];
            shifted = 1;
        }
    if (shifted)
        T *= domain_factor(bounds, face_off, faces, sres, rank_of[c[0] + nb[0] * (c[1] + nb[1] * c[2])],
                           o, dir, dist, x);
    /* The blocks ahead of x whose closed box holds x (x on a plane of this
     * block that the ray crosses into them at x): the walk back never visits
     * them, but float32 can put the ray's last samples before x on their
     * entry face (a grazing ray), and those are theirs (domain_factor reads
     * their local T at x: 1 where they hold none). */
    int ahead[3];
    for (int a = 0; a < 3; ++a) {
        ahead[a] = 0;
        if (fabs(bd[a]) < FLT_MIN) continue;
        if (bd[a] < 0.0f && c[a] + 1 < nb[a] && xo[a] == planes[poff[a] + c[a] + 1]) ahead[a] = 1;
        if (bd[a] > 0.0f && c[a] > 0 && xo[a] == planes[poff[a] + c[a]]) ahead[a] = -1;
    }
    for (int m = 1; m < 8 && T > 0.0f; ++m) {
        if (((m & 1) && !ahead[0]) || ((m & 2) && !ahead[1]) || ((m & 4) && !ahead[2])) continue;
        int e0 = c[0] + ((m & 1) ? ahead[0] : 0), e1 = c[1] + ((m & 2) ? ahead[1] : 0),
            e2 = c[2] + ((m & 4) ? ahead[2] : 0);
        T *= domain_factor(bounds, face_off, faces, sres, rank_of[e0 + nb[0] * (e1 + nb[1] * e2)],
                           o, dir, dist, x);
    }
    for (int guard = 0; guard < nb[0] + nb[1] + nb[2] + 3 && T > 0.0f; ++guard) {
        float texit = INFINITY;
        for (int a = 0; a < 3; ++a) {
            if (fabs(bd[a]) < FLT_MIN) continue;
            float plane = planes[poff[a] + c[a] + (bd[a] > 0.0f)];
            texit = fmin(texit, (plane - xo[a]) / bd[a]);
        }
        if (!(texit < dist)) break;             /* the light is in this block */
        int out = 0;
        for (int a = 0; a < 3; ++a) {
            if (fabs(bd[a]) < FLT_MIN) continue;
            float plane = planes[poff[a] + c[a] + (bd[a] > 0.0f)];
            if ((plane - xo[a]) / bd[a] == texit) {
                c[a] += bd[a] > 0.0f ? 1 : -1;
                out |= c[a] < 0 || c[a] >= nb[a];
            }
        }
        if (out) break;                         /* left the volume */
        int d = rank_of[c[0] + nb[0] * (c[1] + nb[1] * c[2])];
        T *= domain_factor(bounds, face_off, faces, sres, d, o, dir, dist, x);
    }
#endif
    return T;
}

__kernel void shadow_global(
    __global float *transmittance, grid_t grid,
    __constant const light_t *lights, int nlights,
    /* the face exchange's result: every domain's bounds and sent faces */
    int me, int ndomains,
    __global const float *bounds, __global const int *face_off, __global const float *faces,
    /* block-walk: the block grid */
    int4 blocks, int4 me_index, __global const int *rank_of, __global const float *planes)
{
    int i = get_global_id(0), j = get_global_id(1), k = get_global_id(2);
    int4 sres = grid.res;
    if (i >= sres.x || j >= sres.y || k >= sres.z) return;
    float3 x = shadow_vertex(&grid, i, j, k);
    size_t n = (size_t)sres.x * sres.y * sres.z;
    size_t idx = i + sres.x * (j + sres.y * (size_t)k);
    for (int l = 0; l < nlights; ++l) {
        light_t light = lights[l];
        float3 o, dir;
        float dist;
        if (!light_ray(&light, x, &o, &dir, &dist)) continue;   /* T = 1: nothing between */
        size_t at = l * n + idx;
        transmittance[at] = global_factor(bounds, face_off + 6 * ndomains * l, faces, sres, me,
                                          ndomains, blocks, me_index, rank_of, planes,
                                          o, dir, dist, x, transmittance[at]);
    }
}
