/* The device's ceilings for miniapp-bench (drivers/bench.py): what the
 * kernels' work costs at the least on this device.
 *
 * stream_copy: out = in over n float4s (streaming bandwidth).
 * fetch_march: the render kernel's rays (same camera, clip and sample
 * positions, cl/render.cl), every sample a trilinear fetch and nothing else
 * (no transfer function, shading, compositing, ownership or skipping); out
 * holds the sum (so the fetches are not optimised away) and the number of
 * samples taken per pixel. */
#include "common.h"

__kernel void stream_copy(__global const float4 *in, __global float4 *out, int n)
{
    int i = get_global_id(0);
    if (i < n) out[i] = in[i];
}

__kernel void fetch_march(__global const float *vol, volume_t v, camera_t cam,
                          __global float2 *out)
{
    int px = get_global_id(0), py = get_global_id(1);
    if (px >= cam.rect.z || py >= cam.rect.w) return;
    int i = cam.rect.x + px, j = cam.rect.y + py;
    float3 dir = pixel_ray(&cam, i, j);          /* MODEL.md 3 */
    float3 o = cam.eye.xyz;
    float3 lo, hi, sp = 1.0f / v.inv_spacing.xyz;
    owned_box(&v, &lo, &hi);
    float sum = 0.0f;
    int n = 0;
    float t0, t1;
    if (clip_ray(o, dir, lo, hi, &t0, &t1) && t1 >= 0.0f) {
        int k0 = max(0, (int)ceil(fmax(t0, 0.0f) / cam.step));
        int k1 = (int)floor(t1 / cam.step);
        for (int k = k0; k <= k1; ++k) {
            sum += sample_volume(vol, &v, world_to_index(&v, ray_point(o, dir, k, cam.step)));
            ++n;
        }
    }
    out[py * cam.rect.z + px] = (float2)(sum, (float)n);
}
