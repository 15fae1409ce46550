/*
 * Exact 8-connected A* and line-of-sight checks on an occupancy grid, compiled for speed
 * (the Python side is csweep_mj/sim/planner.py).
 *
 * Graph: one node per free cell; orthogonal moves cost 1, diagonal moves cost sqrt(2). A diagonal
 * move is allowed only when both orthogonal cells it passes between are free, so a path never
 * clips the corner of a blocked cell.
 *
 * Exact arithmetic: every path cost is n_straight + n_diagonal * sqrt(2) with integer counts, and
 * the search keeps those counts per cell. Costs become doubles only from the integer counts
 * (never accumulated step by step), so equal costs give bit-identical doubles and distinct costs
 * keep their order: two distinct values a + b*sqrt(2) below T differ by at least about 1/(3T),
 * far more than the double rounding (about 4e-16 T) while T < 1e7, i.e. on any grid of up to
 * about 7 million cells (beyond that, paths are shortest up to rounding). With the octile
 * heuristic, which is consistent on this graph, no cell is improved after it is expanded and the
 * path found is a shortest one.
 *
 * Open set: an indexed binary min-heap (each open cell appears once; a cheaper path to it moves
 * its entry up). Ties: lower f first, then higher g (deeper first), then lower cell index.
 *
 * Memory: the per-cell state and the heap live in one module-level workspace that grows as needed
 * and is reused; a generation stamp marks the cells the current search has reached, so nothing is
 * cleared between searches. The search holds the GIL (it takes milliseconds), which keeps the
 * shared workspace safe.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <stdint.h>
#include <stdlib.h>
#include <string.h>

static const double SQRT2 = 1.4142135623730951;

typedef struct {
    uint32_t stamp;     /* generation of the search that last reached the cell */
    int32_t parent;     /* predecessor (padded index) */
    int32_t n_straight; /* orthogonal moves on the best path found so far */
    int32_t n_diagonal; /* diagonal moves on the best path found so far */
    int32_t heap_pos;   /* index in the open heap, CLOSED once expanded */
} CellState;

#define CLOSED (-1)

typedef struct {
    double f;     /* g + octile heuristic */
    float g;      /* cost so far, for tie-breaking only */
    int32_t node; /* padded index of the cell */
} HeapEntry;

typedef struct {
    uint8_t *blocked;   /* (H + 2) x (W + 2) copy of the grid, border blocked */
    CellState *cells;   /* per padded cell */
    size_t n_padded;    /* cells allocated */
    HeapEntry *heap;    /* open set */
    size_t heap_size;   /* entries in use */
    size_t heap_capacity;
    uint32_t generation;
} Workspace;

static Workspace ws = {NULL, NULL, 0, NULL, 0, 0, 0};

/* 1 when a should leave the heap before b. */
static inline int entry_before(const HeapEntry *a, const HeapEntry *b)
{
    if (a->f != b->f) {
        return a->f < b->f;
    }
    if (a->g != b->g) {
        return a->g > b->g;
    }
    return a->node < b->node;
}

static inline void heap_place(size_t i, HeapEntry entry)
{
    ws.heap[i] = entry;
    ws.cells[entry.node].heap_pos = (int32_t)i;
}

static void sift_up(size_t i, HeapEntry entry)
{
    while (i > 0) {
        size_t parent = (i - 1) / 2;
        if (!entry_before(&entry, &ws.heap[parent])) {
            break;
        }
        heap_place(i, ws.heap[parent]);
        i = parent;
    }
    heap_place(i, entry);
}

static int heap_push(HeapEntry entry)
{
    if (ws.heap_size == ws.heap_capacity) {
        size_t capacity = ws.heap_capacity ? 2 * ws.heap_capacity : 4096;
        HeapEntry *items = realloc(ws.heap, capacity * sizeof(HeapEntry));
        if (items == NULL) {
            return -1;
        }
        ws.heap = items;
        ws.heap_capacity = capacity;
    }
    sift_up(ws.heap_size++, entry);
    return 0;
}

static HeapEntry heap_pop(void)
{
    HeapEntry top = ws.heap[0];
    HeapEntry last = ws.heap[--ws.heap_size];
    size_t n = ws.heap_size;
    size_t i = 0;
    if (n > 0) {
        for (;;) {
            size_t child = 2 * i + 1;
            if (child >= n) {
                break;
            }
            if (child + 1 < n && entry_before(&ws.heap[child + 1], &ws.heap[child])) {
                child++;
            }
            if (!entry_before(&ws.heap[child], &last)) {
                break;
            }
            heap_place(i, ws.heap[child]);
            i = child;
        }
        heap_place(i, last);
    }
    ws.cells[top.node].heap_pos = CLOSED;
    return top;
}

/* Make room for a padded grid of n_padded cells and copy the grid into it; -1 on no memory. */
static int workspace_load(const uint8_t *blocked, int height, int width)
{
    size_t n_padded = (size_t)(height + 2) * (size_t)(width + 2);
    if (n_padded > ws.n_padded) {
        uint8_t *grid = realloc(ws.blocked, n_padded);
        if (grid == NULL) {
            return -1;
        }
        ws.blocked = grid;
        CellState *cells = realloc(ws.cells, n_padded * sizeof(CellState));
        if (cells == NULL) {
            return -1;
        }
        memset(cells, 0, n_padded * sizeof(CellState));
        ws.cells = cells;
        ws.n_padded = n_padded;
        ws.generation = 0;
    }
    int stride = width + 2;
    memset(ws.blocked, 1, (size_t)stride);
    memset(ws.blocked + (size_t)(height + 1) * stride, 1, (size_t)stride);
    for (int r = 0; r < height; r++) {
        uint8_t *row = ws.blocked + (size_t)(r + 1) * stride;
        row[0] = 1;
        memcpy(row + 1, blocked + (size_t)r * width, (size_t)width);
        row[width + 1] = 1;
    }
    if (++ws.generation == 0) { /* stamps wrapped: forget them all */
        memset(ws.cells, 0, ws.n_padded * sizeof(CellState));
        ws.generation = 1;
    }
    ws.heap_size = 0;
    return 0;
}

static inline double octile_f(int32_t straight, int32_t diagonal, int d_row, int d_col)
{
    int a = d_row < 0 ? -d_row : d_row;
    int b = d_col < 0 ? -d_col : d_col;
    int lo = a < b ? a : b;
    int hi = a < b ? b : a;
    return (double)(straight + (hi - lo)) + (double)(diagonal + lo) * SQRT2;
}

typedef struct {
    int found;        /* 1 when the goal was reached */
    int oom;          /* 1 when memory ran out */
    int64_t expanded; /* cells expanded */
} SearchResult;

/* A* between padded indices start and goal of the loaded grid (stride = width + 2). */
static SearchResult search(int stride, int32_t start, int32_t goal)
{
    const int MOVE_DR[8] = {-1, 1, 0, 0, -1, -1, 1, 1};
    const int MOVE_DC[8] = {0, 0, -1, 1, -1, 1, -1, 1};
    int32_t offset[8];
    for (int k = 0; k < 8; k++) {
        offset[k] = MOVE_DR[k] * stride + MOVE_DC[k];
    }
    const uint8_t *blocked = ws.blocked;
    CellState *cells = ws.cells;
    const uint32_t generation = ws.generation;
    const int goal_r = goal / stride;
    const int goal_c = goal % stride;
    SearchResult result = {0, 0, 0};

    CellState *first = &cells[start];
    first->stamp = generation;
    first->parent = start;
    first->n_straight = 0;
    first->n_diagonal = 0;
    HeapEntry entry = {octile_f(0, 0, goal_r - start / stride, goal_c - start % stride), 0.0f,
                       start};
    if (heap_push(entry) < 0) {
        result.oom = 1;
        return result;
    }
    while (ws.heap_size > 0) {
        HeapEntry top = heap_pop();
        int32_t u = top.node;
        const CellState *cu = &cells[u];
        const int r = u / stride;
        const int c = u % stride;
        result.expanded++;
        if (u == goal) {
            result.found = 1;
            return result;
        }
        for (int k = 0; k < 8; k++) {
            int32_t v = u + offset[k];
            if (blocked[v]) {
                continue;
            }
            const int is_diagonal = k >= 4;
            if (is_diagonal && (blocked[u + MOVE_DC[k]] || blocked[u + MOVE_DR[k] * stride])) {
                continue; /* corner rule: both orthogonal neighbours must be free */
            }
            const int32_t s = cu->n_straight + !is_diagonal;
            const int32_t d = cu->n_diagonal + is_diagonal;
            const double g = (double)s + (double)d * SQRT2;
            CellState *cv = &cells[v];
            const int seen = cv->stamp == generation;
            if (seen && (cv->heap_pos == CLOSED ||
                         g >= (double)cv->n_straight + (double)cv->n_diagonal * SQRT2)) {
                continue;
            }
            cv->parent = u;
            cv->n_straight = s;
            cv->n_diagonal = d;
            HeapEntry next = {
                octile_f(s, d, goal_r - (r + MOVE_DR[k]), goal_c - (c + MOVE_DC[k])), (float)g,
                v};
            if (seen) {
                sift_up((size_t)cv->heap_pos, next);
            } else {
                cv->stamp = generation;
                if (heap_push(next) < 0) {
                    result.oom = 1;
                    return result;
                }
            }
        }
    }
    return result;
}

/* Parse (blocked, height, width) and load the grid into the workspace; 0 on success. */
static int load_grid(Py_buffer *view, Py_ssize_t height, Py_ssize_t width)
{
    if (height <= 0 || width <= 0 || height > (1 << 14) || width > (1 << 14)) {
        PyErr_SetString(PyExc_ValueError, "grid height and width must be in 1..16384");
        return -1;
    }
    if (view->len != height * width) {
        PyErr_Format(PyExc_ValueError, "blocked buffer has %zd bytes, expected %zd", view->len,
                     height * width);
        return -1;
    }
    if (workspace_load((const uint8_t *)view->buf, (int)height, (int)width) < 0) {
        PyErr_NoMemory();
        return -1;
    }
    return 0;
}

PyDoc_STRVAR(astar_search_doc,
             "search(blocked, height, width, start, goal) -> (n_straight, n_diagonal, path, "
             "expanded)\n\n"
             "Shortest 8-connected path between two free cells of a row-major occupancy grid.\n"
             "blocked: a C-contiguous buffer of height*width bytes, nonzero = blocked.\n"
             "start, goal: flat cell indices. path: bytes of native int64 flat indices, start\n"
             "to goal, or None (with zero counts) when the goal cannot be reached.");

static PyObject *astar_search(PyObject *module, PyObject *args)
{
    (void)module;
    Py_buffer view;
    Py_ssize_t height;
    Py_ssize_t width;
    Py_ssize_t start;
    Py_ssize_t goal;
    if (!PyArg_ParseTuple(args, "y*nnnn", &view, &height, &width, &start, &goal)) {
        return NULL;
    }
    PyObject *out = NULL;
    if (load_grid(&view, height, width) < 0) {
        goto done;
    }
    if (start < 0 || start >= height * width || goal < 0 || goal >= height * width) {
        PyErr_SetString(PyExc_ValueError, "start and goal must be flat indices inside the grid");
        goto done;
    }
    const int stride = (int)width + 2;
    const int32_t start_p = (int32_t)((start / width + 1) * stride + start % width + 1);
    const int32_t goal_p = (int32_t)((goal / width + 1) * stride + goal % width + 1);
    if (ws.blocked[start_p] || ws.blocked[goal_p]) {
        PyErr_SetString(PyExc_ValueError, "start and goal must be free cells");
        goto done;
    }
    SearchResult result = search(stride, start_p, goal_p);
    if (result.oom) {
        PyErr_NoMemory();
        goto done;
    }
    if (!result.found) {
        out = Py_BuildValue("iiOL", 0, 0, Py_None, (long long)result.expanded);
        goto done;
    }
    Py_ssize_t length = 1;
    for (int32_t v = goal_p; v != start_p; v = ws.cells[v].parent) {
        length++;
    }
    PyObject *path = PyBytes_FromStringAndSize(NULL, length * (Py_ssize_t)sizeof(int64_t));
    if (path == NULL) {
        goto done;
    }
    int64_t *flat = (int64_t *)PyBytes_AS_STRING(path);
    int32_t v = goal_p;
    for (Py_ssize_t i = length - 1; i >= 0; i--) {
        flat[i] = (int64_t)(v / stride - 1) * width + (v % stride - 1);
        v = ws.cells[v].parent;
    }
    out = Py_BuildValue("iiNL", (int)ws.cells[goal_p].n_straight,
                        (int)ws.cells[goal_p].n_diagonal, path, (long long)result.expanded);
done:
    PyBuffer_Release(&view);
    return out;
}

static inline Py_ssize_t floor_div(Py_ssize_t a, Py_ssize_t b) /* b > 0 */
{
    Py_ssize_t q = a / b;
    return (a % b != 0 && a < 0) ? q - 1 : q;
}

PyDoc_STRVAR(astar_line_of_sight_doc,
             "line_of_sight(blocked, height, width, r0, c0, r1, c1) -> bool\n\n"
             "Whether no blocked cell's closed square touches the segment between the centres\n"
             "of cells (r0, c0) and (r1, c1) (a corner touch counts), in exact integer\n"
             "arithmetic. Both cells must lie inside the grid.");

static PyObject *astar_line_of_sight(PyObject *module, PyObject *args)
{
    (void)module;
    Py_buffer view;
    Py_ssize_t height;
    Py_ssize_t width;
    Py_ssize_t r0, c0, r1, c1;
    if (!PyArg_ParseTuple(args, "y*nnnnnn", &view, &height, &width, &r0, &c0, &r1, &c1)) {
        return NULL;
    }
    PyObject *out = NULL;
    if (height <= 0 || width <= 0 || view.len != height * width) {
        PyErr_SetString(PyExc_ValueError, "blocked buffer does not match height * width");
        goto done;
    }
    if (r0 < 0 || r0 >= height || r1 < 0 || r1 >= height || c0 < 0 || c0 >= width || c1 < 0 ||
        c1 >= width) {
        PyErr_SetString(PyExc_ValueError, "segment end cells must lie inside the grid");
        goto done;
    }
    const uint8_t *blocked = (const uint8_t *)view.buf;
    /* Walk along the major axis (a), one strip of cells per major coordinate, rows of the minor
     * axis (b) spanned by the segment inside the strip; see planner.supercover_cells. */
    const int transpose = (r1 > r0 ? r1 - r0 : r0 - r1) > (c1 > c0 ? c1 - c0 : c0 - c1);
    Py_ssize_t a0 = transpose ? r0 : c0, b0 = transpose ? c0 : r0;
    Py_ssize_t a1 = transpose ? r1 : c1, b1 = transpose ? c1 : r1;
    if (a1 < a0) {
        Py_ssize_t t = a0;
        a0 = a1;
        a1 = t;
        t = b0;
        b0 = b1;
        b1 = t;
    }
    const Py_ssize_t da = a1 - a0, db = b1 - b0;
    int clear = 1;
    for (Py_ssize_t a = a0; a <= a1 && clear; a++) {
        Py_ssize_t lo_b = b0, hi_b = b0;
        if (da > 0) {
            Py_ssize_t x2_lo = 2 * a - 1 > 2 * a0 ? 2 * a - 1 : 2 * a0;
            Py_ssize_t x2_hi = 2 * a + 1 < 2 * a1 ? 2 * a + 1 : 2 * a1;
            Py_ssize_t n_a = 2 * b0 * da + db * (x2_lo - 2 * a0);
            Py_ssize_t n_b = 2 * b0 * da + db * (x2_hi - 2 * a0);
            Py_ssize_t n_lo = n_a < n_b ? n_a : n_b;
            Py_ssize_t n_hi = n_a < n_b ? n_b : n_a;
            lo_b = -floor_div(da - n_lo, 2 * da);
            hi_b = floor_div(n_hi + da, 2 * da);
        }
        for (Py_ssize_t b = lo_b; b <= hi_b; b++) {
            Py_ssize_t index = transpose ? a * width + b : b * width + a;
            if (blocked[index]) {
                clear = 0;
                break;
            }
        }
    }
    out = PyBool_FromLong(clear);
done:
    PyBuffer_Release(&view);
    return out;
}

static PyMethodDef astar_methods[] = {
    {"search", astar_search, METH_VARARGS, astar_search_doc},
    {"line_of_sight", astar_line_of_sight, METH_VARARGS, astar_line_of_sight_doc},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef astar_module = {
    PyModuleDef_HEAD_INIT,
    "_astar",
    "Exact 8-connected A* (binary heap, octile costs, corner rule) and line of sight on a grid.",
    -1,
    astar_methods,
    NULL,
    NULL,
    NULL,
    NULL,
};

PyMODINIT_FUNC PyInit__astar(void)
{
    return PyModule_Create(&astar_module);
}
