/* Local shadow volume generation (paper 3.2.1, MODEL.md 6): the light
 * transmittance at every vertex of this rank's L x W x H shadow grid, the
 * light ray marched through this rank's own cells only.  One work item per
 * shadow-grid vertex; grid layout x fastest: i + L (j + W k). */
#include "common.h"

__kernel void shadow_local(
    __global const float *vol, int4 dim, int4 off, int4 own_lo, int4 own_hi,
    int4 closed, float4 origin, float4 inv_spacing,
    __constant const float *tf_pts, float tf_smin, float tf_inv_srange, int tf_n,
    float4 light, float light_step, float r_light,
    int4 sres, float4 slo, float4 shi,
    __global const uchar *occ, int4 mdim,
    __global float *transmittance)
{
    int i = get_global_id(0), j = get_global_id(1), k = get_global_id(2);
    if (i >= sres.x || j >= sres.y || k >= sres.z) return;
    volume_t v = {dim, off, own_lo, own_hi, closed, origin, inv_spacing};
    tf_t tf = {tf_smin, tf_inv_srange, tf_n, 0.0f};
    /* Vertex position: exact at both ends of each axis (the domain's faces). */
    float3 f = (float3)((float)i, (float)j, (float)k) / convert_float3(sres.xyz - 1);
    float3 x = mix(slo.xyz, shi.xyz, f);
    if (i == sres.x - 1) x.x = shi.x;
    if (j == sres.y - 1) x.y = shi.y;
    if (k == sres.z - 1) x.z = shi.z;
    skip_t sk = {occ, mdim};
    float tau = light_depth_skip(vol, &v, &sk, tf_pts, &tf, light.xyz, x, light_step, r_light);
    transmittance[i + sres.x * (j + sres.y * k)] = exp(-tau);
}
