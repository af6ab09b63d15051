/* Local shadow volume generation (paper 3.2.1, MODEL.md 6), the "march"
 * method: the light transmittance at every vertex of this rank's L x W x H
 * shadow grid, the light ray marched through this rank's own cells only,
 * for every light in one launch (one grid per light, grid l at l L W H).
 * One work item per shadow-grid vertex; grid layout x fastest: i + L (j + W k).
 * Built with SKIP_HIDDEN (shadow.skip_hidden) it also takes `needed`, one
 * byte per vertex (shadow/local.py visible_vertices): a vertex that no
 * visible sample reads marches no ray and holds NaN ("not computed"). */
#include "common.h"

/* A COUNT_LIGHT_SAMPLES build (miniapp-bench) writes each light ray's
 * samples taken (common.h ray_depth) in place of T. */
#ifdef COUNT_LIGHT_SAMPLES
#define COUNTED(T_, N_) (N_)
#else
#define COUNTED(T_, N_) (T_)
#endif

#ifdef SKIP_HIDDEN
#define HIDDEN_ARG __global const uchar *needed,
#else
#define HIDDEN_ARG
#endif

__kernel void shadow_local(
    __global const float *vol, volume_t v,
    __constant const float *tf_pts, tf_t tf,
    __global const uchar *occ, int4 mdim,
    __constant const light_t *lights, int nlights, grid_t grid,
    HIDDEN_ARG
    __global float *transmittance)
{
    int i = get_global_id(0), j = get_global_id(1), k = get_global_id(2);
    if (i >= grid.res.x || j >= grid.res.y || k >= grid.res.z) return;
    float3 x = shadow_vertex(&grid, i, j, k);
    skip_t sk = {occ, mdim};
    size_t n = (size_t)grid.res.x * grid.res.y * grid.res.z;
    size_t idx = i + grid.res.x * (j + grid.res.y * (size_t)k);
#ifdef SKIP_HIDDEN
    if (!needed[idx]) {
        for (int l = 0; l < nlights; ++l) transmittance[l * n + idx] = COUNTED(NAN, 0.0f);
        return;
    }
#endif
    for (int l = 0; l < nlights; ++l) {
        light_t light = lights[l];
        float tau = light_depth_skip(vol, &v, &sk, tf_pts, &tf, &light, x);
        transmittance[l * n + idx] = COUNTED(exp(-tau), tau);
    }
}
