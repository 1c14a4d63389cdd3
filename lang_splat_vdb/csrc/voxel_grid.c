/* Voxel-grid kernels for localize's clustering (lang_splat_vdb/voxel_kernel.py builds and
 * loads this file): the k-th nearest neighbour distances behind the derived radius, and the
 * connected components of occupied voxels. localize.py has the NumPy / SciPy way of both
 * (a k-d tree, a sorted key array and scipy's connected_components), which the tests hold
 * equal to these: the same distances, the same labels.
 *
 * A grid is a hash table of the occupied cells (open addressing, keyed by the cells' packed
 * integer coordinates, growing with the cells) and the points of each cell in one array (a
 * counting sort): O(n) to build, with no sort. On the 2-core dev machine, for 10k matches,
 * the k-d tree took 2 ms to build and its 512 queries 1.3 ms, and the sorted keys with
 * scipy's components 3.3 ms; here the radius's distances take ~2 and the components ~1.
 */

#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

typedef struct {
    int64_t key; /* packed cell coordinates, -1 where the slot is empty */
    int64_t cell; /* its cell number */
} slot_t;

typedef struct {
    int64_t cap;       /* slots, a power of two >= 2 x cells */
    slot_t *slots;
    int64_t n_cells;
    int64_t *start;    /* [n_cells + 1] offsets of each cell's points in cell order */
    int64_t *cell_key; /* [n_cells] key of each cell */
} grid_t;

static inline uint64_t mix(uint64_t x) { /* splitmix64's finaliser */
    x ^= x >> 30;
    x *= 0xBF58476D1CE4E5B9ULL;
    x ^= x >> 27;
    x *= 0x94D049BB133111EBULL;
    x ^= x >> 31;
    return x;
}

static inline slot_t *find_slot(slot_t *slots, int64_t cap, int64_t key) {
    uint64_t s = mix((uint64_t)key) & (uint64_t)(cap - 1);
    while (slots[s].key != -1 && slots[s].key != key) s = (s + 1) & (uint64_t)(cap - 1);
    return slots + s;
}

/* cell number of key, or -1 */
static inline int64_t lookup(const grid_t *g, int64_t key) {
    const slot_t *s = find_slot(g->slots, g->cap, key);
    return s->key == -1 ? -1 : s->cell;
}

static void grid_free(grid_t *g) {
    free(g->slots);
    free(g->start);
    free(g->cell_key);
    memset(g, 0, sizeof(*g));
}

/* A table of cap slots holding cells [0, cells) of g; NULL when memory ran out. */
static slot_t *rehash(const grid_t *g, int64_t cells, int64_t cap) {
    slot_t *t = malloc(sizeof(slot_t) * cap);
    if (!t) return NULL;
    memset(t, 0xff, sizeof(slot_t) * cap); /* keys -1 */
    for (int64_t c = 0; c < cells; c++) {
        slot_t *s = find_slot(t, cap, g->cell_key[c]);
        s->key = g->cell_key[c];
        s->cell = c;
    }
    return t;
}

/* Cells of the given keys [n] (>= 0); point_cell [n] receives each point's cell number,
 * and g->start the cells' offsets in cell order. The table grows with the cells (twice
 * their number at most), so that it stays small, and in the cache, where cells hold many
 * points. Few, small allocations: large ones are fresh pages from the kernel each call,
 * and their page faults cost more than the work. Returns 0, or -1 when memory ran out. */
static int grid_build(grid_t *g, const int64_t *key, int64_t n, int32_t *point_cell) {
    memset(g, 0, sizeof(*g));
    int64_t key_cap = 256;
    g->cap = 512;
    g->cell_key = malloc(sizeof(int64_t) * key_cap);
    g->slots = rehash(g, 0, g->cap);
    if (!g->slots || !g->cell_key) return -1;
    int64_t cells = 0;
    for (int64_t i = 0; i < n; i++) {
        slot_t *s = find_slot(g->slots, g->cap, key[i]);
        if (s->key == -1) {
            if (cells == key_cap) {
                int64_t *grown = realloc(g->cell_key, sizeof(int64_t) * 2 * key_cap);
                if (!grown) return -1;
                g->cell_key = grown;
                key_cap *= 2;
            }
            g->cell_key[cells] = key[i];
            s->key = key[i];
            s->cell = cells;
            cells++;
            if (2 * cells > g->cap) {
                slot_t *t = rehash(g, cells, 2 * g->cap);
                if (!t) return -1;
                free(g->slots);
                g->slots = t;
                g->cap *= 2;
                s = find_slot(g->slots, g->cap, key[i]);
            }
        }
        point_cell[i] = (int32_t)s->cell;
    }
    g->n_cells = cells;
    g->start = calloc((size_t)cells + 1, sizeof(int64_t));
    if (!g->start) return -1;
    for (int64_t i = 0; i < n; i++) g->start[point_cell[i] + 1]++;
    for (int64_t c = 0; c < cells; c++) g->start[c + 1] += g->start[c];
    return 0;
}

/* ------------------------------------------------------------------ connected components */

static int64_t root_of(int64_t *parent, int64_t a) {
    while (parent[a] != a) {
        parent[a] = parent[parent[a]]; /* path halving */
        a = parent[a];
    }
    return a;
}

static int cmp_key(const void *a, const void *b) {
    int64_t x = ((const int64_t *)a)[0], y = ((const int64_t *)b)[0];
    return (x > y) - (x < y);
}

/* Components of the occupied voxels (26-neighbourhood) of the packed cell keys [n], laid out
 * as localize.grid_components packs them (one empty layer on each side, so key +- step never
 * wraps onto a touching cell that is not a neighbour). steps [13]: the key steps of half the
 * neighbours. labels [n] receives 0..C-1, numbered by each component's smallest key (as
 * scipy numbers the components of the sorted unique keys). Returns C, or -1 when memory ran
 * out or n >= 2^31 - 1. */
int64_t lsvdb_grid_components(const int64_t *key, int64_t n, const int64_t *steps, int64_t n_steps,
                              int64_t *labels) {
    if (n >= INT32_MAX) return -1;
    grid_t g;
    memset(&g, 0, sizeof(g));
    int32_t *point_cell = malloc(sizeof(int32_t) * (n > 0 ? n : 1));
    int64_t result = -1;
    int64_t *parent = NULL, *comp_min = NULL, *label_of_root = NULL;
    if (!point_cell || grid_build(&g, key, n, point_cell) != 0) goto done;
    int64_t C = g.n_cells;
    parent = malloc(sizeof(int64_t) * (C > 0 ? C : 1));
    if (!parent) goto done;
    for (int64_t c = 0; c < C; c++) parent[c] = c;
    for (int64_t c = 0; c < C; c++) {
        for (int64_t s = 0; s < n_steps; s++) {
            int64_t d = lookup(&g, g.cell_key[c] + steps[s]);
            if (d < 0) continue;
            int64_t a = root_of(parent, c), b = root_of(parent, d);
            if (a != b) parent[a > b ? a : b] = a > b ? b : a;
        }
    }
    /* each root's smallest key, then the roots ranked by it */
    comp_min = malloc(sizeof(int64_t) * 2 * (C > 0 ? C : 1));
    label_of_root = malloc(sizeof(int64_t) * (C > 0 ? C : 1));
    if (!comp_min || !label_of_root) goto done;
    for (int64_t c = 0; c < C; c++) label_of_root[c] = -1;
    for (int64_t c = 0; c < C; c++) {
        int64_t r = root_of(parent, c);
        if (label_of_root[r] == -1) {
            label_of_root[r] = 0;
            comp_min[2 * r] = g.cell_key[c];
        } else if (g.cell_key[c] < comp_min[2 * r]) {
            comp_min[2 * r] = g.cell_key[c];
        }
    }
    int64_t roots = 0;
    for (int64_t c = 0; c < C; c++)
        if (label_of_root[c] == 0) { /* pairs (smallest key, root), packed to the front */
            comp_min[2 * roots] = comp_min[2 * c];
            comp_min[2 * roots + 1] = c;
            roots++;
        }
    qsort(comp_min, (size_t)roots, 2 * sizeof(int64_t), cmp_key);
    for (int64_t i = 0; i < roots; i++) label_of_root[comp_min[2 * i + 1]] = i;
    for (int64_t i = 0; i < n; i++) labels[i] = label_of_root[root_of(parent, point_cell[i])];
    result = roots;
done:
    grid_free(&g);
    free(point_cell);
    free(parent);
    free(comp_min);
    free(label_of_root);
    return result;
}

/* ------------------------------------------------------------------ k-th nearest distances */

/* insert d2 into best[0..k) (ascending, `have` filled) */
static inline void keep_best(double *best, int *have, int k, double d2) {
    if (*have == k && d2 >= best[k - 1]) return;
    int i = *have < k ? (*have)++ : k - 1;
    while (i > 0 && best[i - 1] > d2) {
        best[i] = best[i - 1];
        i--;
    }
    best[i] = d2;
}

static inline double dist2(const double *a, const double *b) {
    double d0 = a[0] - b[0], d1 = a[1] - b[1], d2 = a[2] - b[2];
    return d0 * d0 + d1 * d1 + d2 * d2;
}

static inline int64_t cell_of(double x, double lo, double inv, int64_t dim) {
    int64_t c = (int64_t)((x - lo) * inv);
    return c < 0 ? 0 : (c >= dim ? dim - 1 : c);
}

typedef struct {
    double lo[3], h, inv;
    int64_t dims[3];
} lattice_t;

static lattice_t lattice(const double lo[3], const double hi[3], double h) {
    lattice_t L;
    L.h = h;
    L.inv = 1.0 / h;
    for (int a = 0; a < 3; a++) {
        L.lo[a] = lo[a];
        L.dims[a] = (int64_t)((hi[a] - lo[a]) * L.inv) + 1;
    }
    return L;
}

static inline int64_t key_of(const lattice_t *L, const double *x) {
    return (cell_of(x[0], L->lo[0], L->inv, L->dims[0]) * L->dims[1] + cell_of(x[1], L->lo[1], L->inv, L->dims[1])) *
               L->dims[2] + cell_of(x[2], L->lo[2], L->inv, L->dims[2]);
}

/* Sum over m of the points xyz[i * stride] of the number of those points in their cell,
 * / m: how crowded a point's cell is. -1 when memory ran out. */
static double crowding(const double *xyz, int64_t m, int64_t stride, const lattice_t *L, int64_t *key, int32_t *point_cell) {
    for (int64_t i = 0; i < m; i++) key[i] = key_of(L, xyz + 3 * i * stride);
    grid_t g;
    if (grid_build(&g, key, m, point_cell) != 0) {
        grid_free(&g);
        return -1.0;
    }
    double crowd = 0.0;
    for (int64_t c = 0; c < g.n_cells; c++) {
        double count = (double)(g.start[c + 1] - g.start[c]);
        crowd += count * count;
    }
    grid_free(&g);
    return crowd / (double)m;
}

/* One level of the search pyramid: a grid of cell edge L.h and its points in cell order. */
typedef struct {
    lattice_t L;
    grid_t g;
    int32_t *order;
} level_t;

static void level_free(level_t *lv) {
    grid_free(&lv->g);
    free(lv->order);
    lv->order = NULL;
}

/* key and point_cell: [n] scratch. Returns 0, or -1 when memory ran out. */
static int level_build(level_t *lv, const double *xyz, int64_t n, const double lo[3], const double hi[3], double h,
                       int64_t *key, int32_t *point_cell) {
    lv->L = lattice(lo, hi, h);
    for (int64_t i = 0; i < n; i++) key[i] = key_of(&lv->L, xyz + 3 * i);
    lv->order = malloc(sizeof(int32_t) * n);
    if (!lv->order || grid_build(&lv->g, key, n, point_cell) != 0) return -1;
    int64_t *start = lv->g.start;
    for (int64_t i = 0; i < n; i++) lv->order[start[point_cell[i]]++] = (int32_t)i; /* the starts move to the ends */
    for (int64_t c = lv->g.n_cells; c > 0; c--) start[c] = start[c - 1]; /* and back */
    start[0] = 0;
    return 0;
}

/* The k nearest of the points within `reach` cubes of cells around x's cell, into best
 * (ascending squared distances, *have of them). Returns 1 where they are the k nearest of
 * all points: the k-th is nearer than every cell outside the cube could be. */
static int cube_search(const level_t *lv, const double *xyz, const double *x, int k, int64_t reach_cells, double *best,
                       int *have) {
    const lattice_t *L = &lv->L;
    const int64_t *dims = L->dims;
    int64_t c[3] = {cell_of(x[0], L->lo[0], L->inv, dims[0]), cell_of(x[1], L->lo[1], L->inv, dims[1]),
                    cell_of(x[2], L->lo[2], L->inv, dims[2])};
    *have = 0;
    for (int64_t r = 0; r <= reach_cells; r++) {
        for (int64_t dx = -r; dx <= r; dx++) {
            int64_t X = c[0] + dx;
            if (X < 0 || X >= dims[0]) continue;
            for (int64_t dy = -r; dy <= r; dy++) {
                int64_t Y = c[1] + dy;
                if (Y < 0 || Y >= dims[1]) continue;
                int on_shell = dx == -r || dx == r || dy == -r || dy == r;
                for (int64_t dz = -r; dz <= r; dz += on_shell ? 1 : 2 * r) {
                    int64_t Z = c[2] + dz;
                    if (Z < 0 || Z >= dims[2]) continue;
                    int64_t cell = lookup(&lv->g, (X * dims[1] + Y) * dims[2] + Z);
                    if (cell < 0) continue;
                    for (int64_t t = lv->g.start[cell]; t < lv->g.start[cell + 1]; t++)
                        keep_best(best, have, k, dist2(x, xyz + 3 * (int64_t)lv->order[t]));
                }
            }
        }
        /* Unsearched points lie outside the cube, beyond x's distance to its nearest face
         * (faces on the grid's edge have nothing beyond); the slack covers the rounding of
         * a coordinate at a cell boundary. */
        double reach = INFINITY;
        for (int a = 0; a < 3; a++) {
            if (c[a] - r > 0) reach = fmin(reach, x[a] - (L->lo[a] + (double)(c[a] - r) * L->h));
            if (c[a] + r < dims[a] - 1) reach = fmin(reach, L->lo[a] + (double)(c[a] + r + 1) * L->h - x[a]);
        }
        if (reach == INFINITY) return 1; /* the cube holds the whole grid */
        reach -= 1e-9 * L->h;
        if (*have == k && reach > 0 && best[k - 1] <= reach * reach) return 1;
    }
    return 0;
}

/* For each probe point xyz[probe[i]], the distance to its k-th nearest point of xyz [n, 3]
 * (itself first, at 0), as a k-d tree's query(k=k)[0][:, -1] gives it: kth [p]. 1 <= k <= n.
 * Exact: the grids only order the search. A probe searches the cubes of up to 5 x 5 x 5
 * cells around its own until the k-th distance so far is nearer than the cube's nearest
 * face. Where that does not settle it (a probe in sparse points: noise, a sparser object),
 * it searches again in a grid of 4x coarser cells, and so on (each level built when first
 * needed), up to a grid of one cell. Returns 0, or -1 when memory ran out, for n >= 2^31 - 1
 * and for k outside [1, min(n, 64)]. */
int lsvdb_kth_distances(const double *xyz, int64_t n, const int64_t *probe, int64_t p, int k, double *kth) {
    enum { LEVELS = 16 };
    if (k < 1 || k > n || k > 64 || n >= INT32_MAX) return -1;
    double lo[3] = {INFINITY, INFINITY, INFINITY}, hi[3] = {-INFINITY, -INFINITY, -INFINITY};
    for (int64_t i = 0; i < n; i++)
        for (int a = 0; a < 3; a++) {
            if (xyz[3 * i + a] < lo[a]) lo[a] = xyz[3 * i + a];
            if (xyz[3 * i + a] > hi[a]) hi[a] = xyz[3 * i + a];
        }
    double ext = fmax(hi[0] - lo[0], fmax(hi[1] - lo[1], hi[2] - lo[2]));
    if (!(ext > 0)) { /* every point coincides */
        for (int64_t i = 0; i < p; i++) kth[i] = 0.0;
        return 0;
    }
    /* Small allocations: large ones come as fresh pages from the kernel on every call, and
     * their page faults cost more than the search (the points are read in place, by index). */
    int64_t *key = malloc(sizeof(int64_t) * n);
    int32_t *point_cell = malloc(sizeof(int32_t) * n);
    level_t levels[LEVELS];
    memset(levels, 0, sizeof(levels));
    int built = 0, result = -1;
    if (!key || !point_cell) goto done;
    /* The finest cell edge h: cells that would hold FILL points in a volume filled evenly,
     * shrunk while a point's cell holds more than FILL points on average (surfaces and clumps
     * crowd cells; the average is over points, not cells, as probes are points and sit where
     * the points are dense). The crowding is measured on every (n / 2048)-th point and scaled
     * to all n. By the square root: surfaces fill cells by area. At most 2^20 cells an axis. */
    const double FILL = 16.0;
    int64_t stride = n > 2048 ? n / 2048 : 1, m = n / stride;
    double h = ext / cbrt((double)n / FILL), h_min = ext / 1048576.0;
    for (int attempt = 0; attempt < 8 && h > h_min; attempt++) {
        lattice_t L = lattice(lo, hi, h);
        double crowd = crowding(xyz, m, stride, &L, key, point_cell);
        if (crowd < 0) goto done;
        crowd = 1.0 + (crowd - 1.0) * (double)n / (double)m;
        if (crowd <= FILL) break;
        h *= fmax(sqrt(FILL / crowd), 0.25);
    }
    h = fmax(h, h_min);
    for (int64_t i = 0; i < p; i++) {
        const double *x = xyz + 3 * probe[i];
        double best[64];
        int have = 0;
        for (int lev = 0;; lev++) {
            if (lev == built) {
                /* h >= ext / 4^10, so by level 10 a cell is wider than the points' extent, the
                 * grid at most 2 cells an axis, and its first 5 x 5 x 5 cube holds every point:
                 * the search settles there, well inside LEVELS. */
                if (level_build(&levels[lev], xyz, n, lo, hi, fmin(h * (double)(1 << (2 * lev)), 2.0 * ext), key,
                                point_cell) != 0)
                    goto done;
                built++;
            }
            if (cube_search(&levels[lev], xyz, x, k, 2, best, &have)) break;
        }
        kth[i] = sqrt(best[k - 1]);
    }
    result = 0;
done:
    for (int lev = 0; lev < LEVELS; lev++) level_free(&levels[lev]);
    free(key);
    free(point_cell);
    return result;
}
