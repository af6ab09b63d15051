/* Block set-up for empty-space skipping (cl/common.h empty_macrocell,
 * device_block.py occupancy): each macrocell's value range, one work item
 * per macrocell.  Macrocell m spans the held vertices m * MACRO .. min((m +
 * 1) * MACRO, n - 1) on each axis (neighbours share a vertex plane, as
 * cells do); its range is the least and greatest of those values with NaN
 * ignored (fmin and fmax: IEEE minNum and maxNum), NaN where all are NaN:
 * the numbers device_block._macro_reduce gives with numpy's fmin and fmax,
 * exactly (a minimum or maximum rounds nothing). */
#include "common.h"

__kernel void macrocell_range(__global const float *vol, int4 dim, int4 mdim,
                              __global float2 *out)
{
    int mx = get_global_id(0), my = get_global_id(1), mz = get_global_id(2);
    if (mx >= mdim.x || my >= mdim.y || mz >= mdim.z) return;
    int x0 = mx * MACRO, y0 = my * MACRO, z0 = mz * MACRO;
    int x1 = min(x0 + MACRO, dim.x - 1), y1 = min(y0 + MACRO, dim.y - 1),
        z1 = min(z0 + MACRO, dim.z - 1);
    size_t sy = (size_t)dim.x, sz = (size_t)dim.x * (size_t)dim.y;
    float lo = NAN, hi = NAN;
    for (int z = z0; z <= z1; ++z)
        for (int y = y0; y <= y1; ++y) {
            __global const float *row = vol + (size_t)z * sz + (size_t)y * sy;
            for (int x = x0; x <= x1; ++x) {
                float s = row[x];
                lo = fmin(lo, s);
                hi = fmax(hi, s);
            }
        }
    out[mx + mdim.x * (my + mdim.y * mz)] = (float2)(lo, hi);
}
