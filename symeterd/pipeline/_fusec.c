/* Fusion kernel of the elevation grid (and the pass counter's swept cells, at the end) (symeterd/pipeline/elevation.py; the rule is in that
 * module's docstring, the method in docs/mapping.md, "Fusion kernel").
 *
 * Plain C over the grid's numpy arrays: elevation.py lays out their addresses and the rule's
 * parameters in a ctypes structure (fusec_grid) and passes its address with the scans' point
 * arrays (buffer protocol) to fuse(), which releases the GIL while it fuses. One call fuses a
 * batch of scans, scan by scan; per scan:
 *   1. every valid point into its cell's accumulator (interior cells; wall-band points aside),
 *   2. the interior cells decided, 3. the wall-band points through the lower-envelope rule
 *      against their (just updated) interior reference cells, 4. the band cells decided.
 * A cell touched by the scan keeps its state from before the scan in its accumulator and is
 * marked by a negative last-seen time (-(index + 1)) until the scan is done: neighbour support
 * always reads a neighbour's state from before the scan, so a scan never supports itself and
 * the order in which the cells are decided does not matter.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <math.h>
#include <stdint.h>
#include <stdlib.h>

#if !defined(__FLT16_MAX__)
#error "the grid kernel needs the compiler's _Float16 (the step records are numpy float16)"
#endif

/* bump with any change of fusec_grid or of the function signatures (checked on load) */
#define FUSEC_ABI 3
#define NO_SCAN (-(1 << 30))

typedef struct {
    /* grid: cell of a site point = ((x, y)·axis - origin) / cell */
    int64_t nu, nv;
    double u0_m, v0_m, ua0, ua1, va0, va1, inv_cell;
    /* rule */
    double k2, soft_k2, q_m2_per_ns, envelope_tol_m, wall_tol_m;
    int64_t confirm_scans, support_window_scans, soft_support;
    int64_t tile_shift, n_tiles_v, halo_cells; /* tiles of 2^tile_shift cells a side */
    /* state (numpy arrays, one element per cell unless noted) */
    float *h, *var, *zmin, *zmax, *p_sw, *p_swz;
    int32_t *count;
    int64_t *last;
    uint8_t *p_n;
    uint16_t *p_count;
    int32_t *dep_hi;
    _Float16 *dep_d, *dep_std;
    const uint8_t *is_band;
    const int64_t *band_cells; /* sorted */
    const int32_t *band_ref;   /* reference interior cell of each band cell */
    int64_t n_band;
    uint8_t *dirty; /* per tile */
    /* counters (added to) */
    int64_t points_fused, points_outside, points_wall, points_pending, cells_relearnt;
} fusec_grid;

/* one cell's points of the current scan, and its state from before the scan */
typedef struct {
    int64_t cell, n, t_max, l0;
    double sw, swz, swp, z_lo, z_hi, band_z_lo;
    double h0, P0;
    int32_t iu, iv, rec_hi;
    _Float16 rec_d, rec_std; /* converted only when read (a library call without F16C) */
} acc_t;

/* a point's index and cell */
typedef struct {
    int64_t i, cell;
    int32_t iu, iv;
} cell_pt;


static inline acc_t *cell_acc(fusec_grid *g, acc_t *acc, int64_t *n_acc, int64_t c, int64_t iu, int64_t iv)
{
    int64_t l = g->last[c];
    if (l < 0)
        return &acc[-l - 1];
    acc_t *a = &acc[*n_acc];
    a->cell = c;
    a->iu = (int32_t)iu;
    a->iv = (int32_t)iv;
    a->n = 0;
    a->t_max = INT64_MIN;
    a->l0 = l;
    a->sw = a->swz = a->swp = 0.0;
    a->z_lo = INFINITY;
    a->z_hi = -INFINITY;
    a->band_z_lo = INFINITY;
    a->h0 = g->h[c];
    a->P0 = g->var[c];
    a->rec_hi = g->dep_hi[c];
    a->rec_d = g->dep_d[c];
    a->rec_std = g->dep_std[c];
    g->last[c] = -(++*n_acc);
    return a;
}

static inline void add_point(acc_t *a, double z, double var, double vp, int64_t t)
{
    double w = 1.0 / var;
    a->sw += w;
    a->swz += w * z;
    a->swp += w * vp;
    a->n += 1;
    if (z < a->z_lo) a->z_lo = z;
    if (z > a->z_hi) a->z_hi = z;
    if (t > a->t_max) a->t_max = t;
}

static void mark_dirty(fusec_grid *g, int64_t iu, int64_t iv)
{
    int64_t r = g->halo_cells, sh = g->tile_shift;
    int64_t tu0 = (iu - r > 0 ? iu - r : 0) >> sh, tu1 = (iu + r < g->nu - 1 ? iu + r : g->nu - 1) >> sh;
    int64_t tv0 = (iv - r > 0 ? iv - r : 0) >> sh, tv1 = (iv + r < g->nv - 1 ? iv + r : g->nv - 1) >> sh;
    /* the halo is shorter than a tile: its box spans at most 2 x 2 tiles */
    g->dirty[tu0 * g->n_tiles_v + tv0] = 1;
    g->dirty[tu0 * g->n_tiles_v + tv1] = 1;
    g->dirty[tu1 * g->n_tiles_v + tv0] = 1;
    g->dirty[tu1 * g->n_tiles_v + tv1] = 1;
}

/* Neighbours (8-neighbourhood, state from before the scan) supporting the step d (variance v)
 * of a cell with estimate h, variance Pr, last seen l0: a step record of the same step (within
 * k sigma, same sign) from the last support_window_scans scans, or an estimate updated since
 * the cell was last seen standing clearly off h by that step. */
static int support(const fusec_grid *g, const acc_t *acc, int64_t iu, int64_t iv, double d, double v, double h,
                   double Pr, int64_t l0, int64_t scan)
{
    int n = 0;
    for (int64_t du = -1; du <= 1; du++) {
        int64_t ju = iu + du;
        if (ju < 0 || ju >= g->nu)
            continue;
        for (int64_t dv = -1; dv <= 1; dv++) {
            int64_t jv = iv + dv;
            if ((du == 0 && dv == 0) || jv < 0 || jv >= g->nv)
                continue;
            int64_t j = ju * g->nv + jv, lj = g->last[j];
            const acc_t *a = lj < 0 ? &acc[-lj - 1] : NULL; /* touched by this scan: its state before it */
            int64_t rhi = a ? a->rec_hi : g->dep_hi[j];
            if (rhi >= scan - g->support_window_scans) {
                double rd = (double)(a ? a->rec_d : g->dep_d[j]), rs = (double)(a ? a->rec_std : g->dep_std[j]);
                double dd = d - rd;
                if (dd * dd <= g->k2 * (v + rs * rs) && d * rd > 0) {
                    n++;
                    continue;
                }
            }
            if (a)
                lj = a->l0;
            if (lj > l0) { /* NaN (never seen) fails every test */
                double hj = a ? a->h0 : g->h[j], Pj = a ? a->P0 : g->var[j];
                double s = hj - h, dd = d - s;
                if (s * d > 0 && s * s > g->k2 * (Pr + Pj) && dd * dd <= g->k2 * (v + Pj))
                    n++;
            }
        }
    }
    return n;
}

static inline void record_step(fusec_grid *g, int64_t c, int64_t scan, double d, double v)
{
    g->dep_hi[c] = (int32_t)scan;
    g->dep_d[c] = (_Float16)d;
    g->dep_std[c] = (_Float16)sqrt(v);
}

/* The cell (iu, iv) has just re-learnt a step d (variance v) in this scan: neighbours holding
 * pending evidence of the same step from an earlier scan (their step record) now have a second
 * piece from another scan, this one, and are re-learnt from their pending evidence too. Without
 * it a cell seen in one scan only (the first row of a layer front, whose next row is seen in the
 * next scan) would hold its step pending until it is seen again, maybe only after the tyres
 * packed it. Neighbours touched by this scan are decided by their own scan mean instead. */
static void confirm_neighbours(fusec_grid *g, int64_t iu, int64_t iv, double d, double v, int64_t scan)
{
    for (int64_t du = -1; du <= 1; du++) {
        int64_t ju = iu + du;
        if (ju < 0 || ju >= g->nu)
            continue;
        for (int64_t dv = -1; dv <= 1; dv++) {
            int64_t jv = iv + dv;
            if ((du == 0 && dv == 0) || jv < 0 || jv >= g->nv)
                continue;
            int64_t j = ju * g->nv + jv;
            if (g->last[j] < 0 || g->p_n[j] == 0 || g->dep_hi[j] < scan - g->support_window_scans
                || g->dep_hi[j] >= scan)
                continue;
            double rd = (double)g->dep_d[j], rs = (double)g->dep_std[j], dd = d - rd;
            if (!(dd * dd <= g->k2 * (v + rs * rs) && d * rd > 0) || g->p_n[j] + 1 < g->confirm_scans)
                continue;
            double h = (double)g->p_swz[j] / (double)g->p_sw[j];
            g->h[j] = (float)h;
            g->var[j] = 1.0f / g->p_sw[j];
            g->count[j] = (int32_t)g->p_count[j];
            g->zmin[j] = g->zmax[j] = (float)h; /* the pending evidence keeps no min/max */
            g->p_n[j] = 0;
            g->cells_relearnt += 1;
            mark_dirty(g, ju, jv);
        }
    }
}

/* the change-acceptance rule for one cell's scan mean (elevation.py docstring) */
static void decide(fusec_grid *g, const acc_t *acc, const acc_t *a, int64_t scan)
{
    int64_t c = a->cell, n = a->n;
    double m = a->swz / a->sw;
    double vs = (1.0 + a->swp) / a->sw; /* 1/S + the shared pose variance */
    double wm = a->sw / (1.0 + a->swp); /* weight of the scan mean */
    mark_dirty(g, a->iu, a->iv);
    if (isnan(a->h0)) { /* first sight: the scan mean is the estimate */
        g->h[c] = (float)m;
        g->var[c] = (float)vs;
        g->count[c] = (int32_t)n;
        g->zmin[c] = (float)a->z_lo;
        g->zmax[c] = (float)a->z_hi;
        g->p_n[c] = 0;
        g->dep_hi[c] = NO_SCAN;
        g->points_fused += n;
        return;
    }
    double Pref = a->P0;
    if (g->q_m2_per_ns > 0 && a->l0 > 0) /* random walk since last seen */
        Pref += g->q_m2_per_ns * fmax((double)(a->t_max - a->l0), 0.0);
    double dm = m - a->h0, pv = Pref + vs, d2 = dm * dm;
    int dep = !(d2 <= g->k2 * pv), cand = d2 > g->soft_k2 * pv;
    if (cand && !dep)
        dep = support(g, acc, a->iu, a->iv, dm, pv, a->h0, Pref, a->l0, scan) >= g->soft_support;
    if (!dep) { /* consistent: Kalman update */
        double Pn = 1.0 / (1.0 / Pref + wm);
        g->h[c] = (float)(a->h0 + Pn * (wm * dm));
        g->var[c] = (float)Pn;
        g->count[c] += (int32_t)n;
        g->zmin[c] = (float)fmin((double)g->zmin[c], a->z_lo);
        g->zmax[c] = (float)fmax((double)g->zmax[c], a->z_hi);
        g->p_n[c] = 0;
        if (cand) /* a soft step stays on record: support for the neighbours */
            record_step(g, c, scan, dm, pv);
        else
            g->dep_hi[c] = NO_SCAN;
        g->points_fused += n;
        return;
    }
    record_step(g, c, scan, dm, pv);
    int sup = support(g, acc, a->iu, a->iv, dm, pv, a->h0, Pref, a->l0, scan) > 0;
    int64_t pn = g->p_n[c], pcnt = n;
    double psw = wm, pswz = wm * m;
    if (pn > 0) {
        double osw = g->p_sw[c], oswz = g->p_swz[c], dp = m - oswz / osw;
        if (dp * dp <= g->k2 * (1.0 / osw + 1.0 / wm)) { /* agrees with the pending evidence */
            psw += osw;
            pswz += oswz;
            pcnt += g->p_count[c];
        } else {
            pn = 0; /* restart */
        }
    }
    pn += 1;
    if (pn + sup >= g->confirm_scans) { /* re-learn from the pending evidence alone */
        g->p_n[c] = 0;
        g->h[c] = (float)(pswz / psw);
        g->var[c] = (float)(1.0 / psw);
        g->count[c] = (int32_t)pcnt;
        g->zmin[c] = (float)a->z_lo;
        g->zmax[c] = (float)a->z_hi;
        g->points_fused += n;
        g->cells_relearnt += 1;
        confirm_neighbours(g, a->iu, a->iv, dm, pv, scan);
    } else {
        g->p_sw[c] = (float)psw;
        g->p_swz[c] = (float)pswz;
        g->p_count[c] = (uint16_t)(pcnt < 65535 ? pcnt : 65535);
        g->p_n[c] = (uint8_t)(pn < 255 ? pn : 255);
        g->points_pending += n;
    }
}

static int32_t band_ref(const fusec_grid *g, int64_t c)
{
    int64_t lo = 0, hi = g->n_band; /* c is a band cell: found */
    while (hi - lo > 1) {
        int64_t mid = (lo + hi) / 2;
        if (g->band_cells[mid] <= c) lo = mid; else hi = mid;
    }
    return g->band_ref[lo];
}

/* one scan's points: xyz (n, 3) site metres, var_z, var_pose (NULL: 0), t_ns */
typedef struct {
    int64_t n;
    const double *xyz, *var_z, *var_pose;
    const int64_t *t_ns;
} scan_in;

/* Fuse scans k = 0..n_scans-1 (scan number scan0 + k). Returns the points fused into
 * estimates; -1 if out of memory (nothing fused). */
static int64_t fuse_scans(fusec_grid *g, int64_t n_scans, const scan_in *scans, int64_t scan0)
{
    int64_t most = 0;
    for (int64_t k = 0; k < n_scans; k++)
        if (scans[k].n > most) most = scans[k].n;
    acc_t *acc = malloc((size_t)(most > 0 ? most : 1) * sizeof(acc_t));
    cell_pt *cell_pts = malloc((size_t)(most > 0 ? most : 1) * sizeof(cell_pt));
    cell_pt *cell_of = malloc((size_t)(most > 0 ? most : 1) * sizeof(cell_pt));
    if (!acc || !cell_pts || !cell_of) {
        free(acc);
        free(cell_pts);
        free(cell_of);
        return -1;
    }
    int64_t fused0 = g->points_fused;
    for (int64_t k = 0; k < n_scans; k++) {
        int64_t scan = scan0 + k, n_acc = 0, n_band = 0;
        /* the grid's constants in locals: the stores through the state pointers below could
         * otherwise alias them, and the compiler would reload them for every point */
        const double ua0 = g->ua0, ua1 = g->ua1, va0 = g->va0, va1 = g->va1, u0 = g->u0_m, v0 = g->v0_m;
        const double inv_cell = g->inv_cell, nu_f = (double)g->nu, nv_f = (double)g->nv;
        const int64_t nv = g->nv;
        const uint8_t *is_band = g->is_band;
        const double *xyz = scans[k].xyz, *var_z = scans[k].var_z, *var_pose = scans[k].var_pose;
        const int64_t *t_ns = scans[k].t_ns, i0 = 0, i1 = scans[k].n;
        int64_t outside = 0;
        /* pass 1: each point's cell (-1: dropped), and the cells' state fetched into the cache
         * for all points at once (one miss after the other per point costs twice the time) */
        for (int64_t i = i0; i < i1; i++) {
            double x = xyz[3 * i], y = xyz[3 * i + 1], z = xyz[3 * i + 2], v = var_z[i];
            double fu = (x * ua0 + y * ua1 - u0) * inv_cell;
            double fv = (x * va0 + y * va1 - v0) * inv_cell;
            if (!(fu >= 0 && fu < nu_f && fv >= 0 && fv < nv_f && v > 0 && v < INFINITY && isfinite(z))) {
                cell_of[i - i0].cell = -1;
                continue;
            }
            int32_t iu = (int32_t)fu, iv = (int32_t)fv; /* fu, fv >= 0: trunc = floor */
            int64_t c = iu * nv + iv;
            cell_of[i - i0] = (cell_pt){i, c, iu, iv};
            __builtin_prefetch(&g->last[c], 1);
            __builtin_prefetch(&is_band[c], 0);
            __builtin_prefetch(&g->h[c], 1);
            __builtin_prefetch(&g->var[c], 1);
            __builtin_prefetch(&g->dep_hi[c], 1);
            __builtin_prefetch(&g->count[c], 1);
            __builtin_prefetch(&g->zmin[c], 1);
            __builtin_prefetch(&g->zmax[c], 1);
            __builtin_prefetch(&g->p_n[c], 1);
            __builtin_prefetch(&g->dep_d[c], 1);
            __builtin_prefetch(&g->dep_std[c], 1);
        }
        /* pass 2: the per-cell sums (wall-band points aside) */
        for (int64_t i = i0; i < i1; i++) {
            const cell_pt *pc = &cell_of[i - i0];
            int64_t c = pc->cell;
            if (c < 0) {
                outside++;
                continue;
            }
            if (is_band[c]) {
                cell_pts[n_band++] = *pc;
                continue;
            }
            add_point(cell_acc(g, acc, &n_acc, c, pc->iu, pc->iv), xyz[3 * i + 2], var_z[i], var_pose ? var_pose[i] : 0.0,
                      t_ns[i]);
        }
        g->points_outside += outside;
        int64_t n_inner = n_acc;
        for (int64_t a = 0; a < n_inner; a++)
            decide(g, acc, &acc[a], scan);
        if (n_band) {
            /* wall band: lowest point of the scan per cell first, then the lower envelope */
            for (int64_t b = 0; b < n_band; b++) {
                const cell_pt *bp = &cell_pts[b];
                acc_t *a = cell_acc(g, acc, &n_acc, bp->cell, bp->iu, bp->iv);
                double z = xyz[3 * bp->i + 2];
                if (z < a->band_z_lo) a->band_z_lo = z;
            }
            for (int64_t b = 0; b < n_band; b++) {
                int64_t i = cell_pts[b].i, c = cell_pts[b].cell;
                int32_t r = band_ref(g, c);
                double href = g->h[r], z = xyz[3 * i + 2], v = var_z[i];
                acc_t *a = &acc[-g->last[c] - 1];
                /* the reference is unknown: the band takes nothing yet */
                if (isfinite(href)) {
                    double lim = a->band_z_lo + g->envelope_tol_m + 3.0 * sqrt(v);
                    double lim_ref = href + g->wall_tol_m + 3.0 * sqrt(v + (double)g->var[r]);
                    if (z <= (lim < lim_ref ? lim : lim_ref)) {
                        add_point(a, z, v, var_pose ? var_pose[i] : 0.0, t_ns[i]);
                        continue;
                    }
                }
                g->points_wall++;
            }
            for (int64_t a = n_inner; a < n_acc; a++)
                if (acc[a].n > 0)
                    decide(g, acc, &acc[a], scan);
        }
        for (int64_t a = 0; a < n_acc; a++) /* unmark: last seen */
            g->last[acc[a].cell] = (acc[a].n > 0 && acc[a].t_max > acc[a].l0) ? acc[a].t_max : acc[a].l0;
    }
    free(acc);
    free(cell_pts);
    free(cell_of);
    return g->points_fused - fused0;
}

/* buffer of a C-contiguous array of n_cols (0: 1-d) columns of 8-byte items, kind 'd' or 'i' */
static int get_array(PyObject *o, Py_buffer *b, char kind, Py_ssize_t n_cols, Py_ssize_t *n_rows)
{
    if (PyObject_GetBuffer(o, b, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0)
        return -1;
    const char *f = b->format ? b->format : "B";
    if (*f == '<' || *f == '=' || *f == '@')
        f++;
    int ok = b->itemsize == 8 && f[1] == 0 && (kind == 'd' ? f[0] == 'd' : (f[0] == 'l' || f[0] == 'q'))
             && b->ndim == (n_cols ? 2 : 1) && (!n_cols || b->shape[1] == n_cols)
             && (*n_rows < 0 || b->shape[0] == *n_rows);
    if (!ok) {
        PyBuffer_Release(b);
        PyErr_SetString(PyExc_TypeError, "points: C-contiguous float64 xyz (n, 3), var_z, var_pose and int64 t_ns (n,)");
        return -1;
    }
    *n_rows = b->shape[0];
    return 0;
}

/* fuse(grid_address, scans, scan0) -> points fused; scans: a list of (xyz, var_z, t_ns, var_pose
 * or None) numpy arrays. The GIL is released while fusing. */
static PyObject *py_fuse(PyObject *self, PyObject *args)
{
    (void)self;
    unsigned long long addr;
    long long scan0;
    PyObject *list;
    if (!PyArg_ParseTuple(args, "KO!L", &addr, &PyList_Type, &list, &scan0))
        return NULL;
    Py_ssize_t n = PyList_GET_SIZE(list), n_bufs = 0;
    scan_in *scans = PyMem_Calloc(n ? n : 1, sizeof(scan_in));
    Py_buffer *bufs = PyMem_Calloc(4 * (n ? n : 1), sizeof(Py_buffer));
    PyObject *res = NULL;
    if (!scans || !bufs) {
        PyErr_NoMemory();
        goto done;
    }
    for (Py_ssize_t k = 0; k < n; k++) {
        PyObject *t = PyList_GET_ITEM(list, k);
        if (!PyTuple_Check(t) || PyTuple_GET_SIZE(t) != 4) {
            PyErr_SetString(PyExc_TypeError, "scans: (xyz, var_z, t_ns, var_pose or None) tuples");
            goto done;
        }
        Py_ssize_t rows = -1;
        if (get_array(PyTuple_GET_ITEM(t, 0), &bufs[n_bufs], 'd', 3, &rows) < 0) goto done;
        scans[k].xyz = bufs[n_bufs++].buf;
        if (get_array(PyTuple_GET_ITEM(t, 1), &bufs[n_bufs], 'd', 0, &rows) < 0) goto done;
        scans[k].var_z = bufs[n_bufs++].buf;
        if (get_array(PyTuple_GET_ITEM(t, 2), &bufs[n_bufs], 'i', 0, &rows) < 0) goto done;
        scans[k].t_ns = bufs[n_bufs++].buf;
        if (PyTuple_GET_ITEM(t, 3) != Py_None) {
            if (get_array(PyTuple_GET_ITEM(t, 3), &bufs[n_bufs], 'd', 0, &rows) < 0) goto done;
            scans[k].var_pose = bufs[n_bufs++].buf;
        }
        scans[k].n = rows;
    }
    int64_t fused;
    Py_BEGIN_ALLOW_THREADS
    fused = fuse_scans((fusec_grid *)(uintptr_t)addr, n, scans, scan0);
    Py_END_ALLOW_THREADS
    res = fused < 0 ? PyErr_NoMemory() : PyLong_FromLongLong(fused);
done:
    for (Py_ssize_t i = 0; i < n_bufs; i++)
        PyBuffer_Release(&bufs[i]);
    PyMem_Free(scans);
    PyMem_Free(bufs);
    return res;
}

/* ---- the pass counter's swept cells (passes.py, PassCounter._swept_cells) ----
 * The per-tyre loop of that method over the candidate cells and the step's sub-positions, the
 * same double operations in the same order (built with -ffp-contract=off: no fused
 * multiply-add), so the cells are those the numpy expressions give: for tyre k and cell
 * centre (cu, cv), du = cu - u[s], dv = cv - v[s], along = du*ca[s] + dv*sa[s],
 * across = (-du)*sa[s] + dv*ca[s]; a hit for any s with the along test (a patch:
 * |along| <= ha; a line: sign*along in (-ha, ha]) and |across| <= hb. */

/* a C-contiguous buffer of n 8-byte items of kind 'd' (float64) or 'i' (int64) */
static int get_flat(PyObject *o, Py_buffer *b, char kind, Py_ssize_t n)
{
    if (PyObject_GetBuffer(o, b, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0)
        return -1;
    const char *f = b->format ? b->format : "B";
    if (*f == '<' || *f == '=' || *f == '@')
        f++;
    if (b->itemsize != 8 || f[1] != 0 || !(kind == 'd' ? f[0] == 'd' : (f[0] == 'l' || f[0] == 'q'))
        || b->len != n * 8) {
        PyBuffer_Release(b);
        PyErr_SetString(PyExc_TypeError, "swept_cells: C-contiguous float64 uv (S, 4, 2), ca, sa (S,), half (T, 2)");
        return -1;
    }
    return 0;
}

/* swept_cells(uv, ca, sa, half, rad, tyres, grid, line, sign, ha_line) -> bytes of int64 flat
 * cells, tyre by tyre, each tyre's in the order of numpy's meshgrid(iu, iv, indexing="ij");
 * grid = (u0_m, v0_m, cell_m, nu, nv); rad (T,) the patches' half diagonals (math.hypot). */
static PyObject *py_swept_cells(PyObject *self, PyObject *args)
{
    (void)self;
    PyObject *o_uv, *o_ca, *o_sa, *o_half, *o_rad, *o_tyres;
    double u0, v0, c, sign, ha_line;
    long long nu, nv;
    int line;
    if (!PyArg_ParseTuple(args, "OOOOOO(dddLL)pdd", &o_uv, &o_ca, &o_sa, &o_half, &o_rad, &o_tyres, &u0, &v0, &c,
                          &nu, &nv, &line, &sign, &ha_line))
        return NULL;
    PyObject *tyres = PySequence_Fast(o_tyres, "swept_cells: tyres must be a sequence of indices 0..3");
    if (!tyres)
        return NULL;
    Py_ssize_t n_t = PySequence_Fast_GET_SIZE(tyres);
    Py_buffer b_uv = {0}, b_ca = {0}, b_sa = {0}, b_half = {0}, b_rad = {0};
    int got = 0;
    PyObject *res = NULL;
    int64_t *out = NULL;
    Py_ssize_t n_out = 0, cap = 0;
    Py_ssize_t S = PyObject_Length(o_ca);
    if (S < 0)
        goto done;
    if (get_flat(o_ca, &b_ca, 'd', S) < 0) goto done;
    got = 1;
    if (get_flat(o_sa, &b_sa, 'd', S) < 0) goto done;
    got = 2;
    if (get_flat(o_uv, &b_uv, 'd', S * 8) < 0) goto done;
    got = 3;
    if (get_flat(o_half, &b_half, 'd', n_t * 2) < 0) goto done;
    got = 4;
    if (get_flat(o_rad, &b_rad, 'd', n_t) < 0) goto done;
    got = 5;
    const double *uv = b_uv.buf, *ca = b_ca.buf, *sa = b_sa.buf, *half = b_half.buf, *rad_t = b_rad.buf;
    for (Py_ssize_t j = 0; j < n_t; j++) {
        long k = PyLong_AsLong(PySequence_Fast_GET_ITEM(tyres, j));
        if (k < 0 || k > 3) {
            if (!PyErr_Occurred())
                PyErr_SetString(PyExc_ValueError, "swept_cells: a tyre index is 0..3");
            goto done;
        }
        double ha = line ? ha_line : half[2 * j], hb = half[2 * j + 1], rad = rad_t[j];
        double lo_u = INFINITY, lo_v = INFINITY, hi_u = -INFINITY, hi_v = -INFINITY;
        for (Py_ssize_t s = 0; s < S; s++) {
            double u = uv[8 * s + 2 * k], v = uv[8 * s + 2 * k + 1];
            lo_u = u < lo_u ? u : lo_u;
            hi_u = u > hi_u ? u : hi_u;
            lo_v = v < lo_v ? v : lo_v;
            hi_v = v > hi_v ? v : hi_v;
        }
        lo_u -= rad; lo_v -= rad; hi_u += rad; hi_v += rad;
        int64_t iu0 = (int64_t)floor((lo_u - u0) / c), iu1 = (int64_t)floor((hi_u - u0) / c);
        int64_t iv0 = (int64_t)floor((lo_v - v0) / c), iv1 = (int64_t)floor((hi_v - v0) / c);
        iu0 = iu0 < 0 ? 0 : iu0;
        iv0 = iv0 < 0 ? 0 : iv0;
        iu1 = iu1 > nu - 1 ? nu - 1 : iu1;
        iv1 = iv1 > nv - 1 ? nv - 1 : iv1;
        if (iu1 < iu0 || iv1 < iv0)
            continue;
        for (int64_t iu = iu0; iu <= iu1; iu++) {
            double cu = u0 + ((double)iu + 0.5) * c;
            for (int64_t iv = iv0; iv <= iv1; iv++) {
                double cv = v0 + ((double)iv + 0.5) * c;
                int hit = 0;
                for (Py_ssize_t s = 0; s < S && !hit; s++) {
                    double du = cu - uv[8 * s + 2 * k], dv = cv - uv[8 * s + 2 * k + 1];
                    double along = du * ca[s] + dv * sa[s];
                    double across = -du * sa[s] + dv * ca[s];
                    int in_along;
                    if (line) {
                        along = along * sign;
                        in_along = along > -ha && along <= ha;
                    } else {
                        in_along = fabs(along) <= ha;
                    }
                    hit = in_along && fabs(across) <= hb;
                }
                if (!hit)
                    continue;
                if (n_out == cap) {
                    Py_ssize_t ncap = cap ? 2 * cap : 256;
                    int64_t *p = PyMem_Realloc(out, ncap * sizeof(int64_t));
                    if (!p) {
                        PyErr_NoMemory();
                        goto done;
                    }
                    out = p;
                    cap = ncap;
                }
                out[n_out++] = iu * nv + iv;
            }
        }
    }
    res = PyBytes_FromStringAndSize((const char *)out, n_out * (Py_ssize_t)sizeof(int64_t));
done:
    if (got >= 1) PyBuffer_Release(&b_ca);
    if (got >= 2) PyBuffer_Release(&b_sa);
    if (got >= 3) PyBuffer_Release(&b_uv);
    if (got >= 4) PyBuffer_Release(&b_half);
    if (got >= 5) PyBuffer_Release(&b_rad);
    PyMem_Free(out);
    Py_DECREF(tyres);
    return res;
}

static PyObject *py_grid_size(PyObject *self, PyObject *args)
{
    (void)self;
    (void)args;
    return PyLong_FromSize_t(sizeof(fusec_grid));
}

static PyMethodDef fusec_methods[] = {
    {"fuse", py_fuse, METH_VARARGS, "fuse(grid_address, scans, scan0) -> points fused (elevation.py)"},
    {"swept_cells", py_swept_cells, METH_VARARGS, "swept_cells(uv, ca, sa, half, rad, tyres, grid, line, sign, ha_line) -> bytes of int64 cells (passes.py)"},
    {"grid_size", py_grid_size, METH_NOARGS, "sizeof(fusec_grid): checked against elevation.py's ctypes layout"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef fusec_module = {PyModuleDef_HEAD_INIT, "_fusec", "Elevation grid fusion kernel.", -1,
                                          fusec_methods, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__fusec(void)
{
    PyObject *m = PyModule_Create(&fusec_module);
    if (m && PyModule_AddIntConstant(m, "ABI", FUSEC_ABI) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
