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
#if MACRO == 8
    /* The first eight of a full row's nine values as one float8: eight
     * values per instruction (a 5x shorter set-up at 256^3 on PoCL). */
    float8 lo8 = (float8)(NAN), hi8 = (float8)(NAN);
    int wide = x1 - x0 == 8;
#endif
    for (int z = z0; z <= z1; ++z)
        for (int y = y0; y <= y1; ++y) {
            __global const float *row = vol + (size_t)z * sz + (size_t)y * sy;
            int x = x0;
#if MACRO == 8
            if (wide) {
                float8 r = LOAD8(row + x0);
                lo8 = fmin(lo8, r);
                hi8 = fmax(hi8, r);
                x += 8;
            }
#endif
            for (; x <= x1; ++x) {
                float s = row[x];
                lo = fmin(lo, s);
                hi = fmax(hi, s);
            }
        }
#if MACRO == 8
    float4 l4 = fmin(lo8.lo, lo8.hi), h4 = fmax(hi8.lo, hi8.hi);
    float2 l2 = fmin(l4.lo, l4.hi), h2 = fmax(h4.lo, h4.hi);
    lo = fmin(lo, fmin(l2.x, l2.y));
    hi = fmax(hi, fmax(h2.x, h2.y));
#endif
    out[mx + mdim.x * (my + mdim.y * mz)] = (float2)(lo, hi);
}
