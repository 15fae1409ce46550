/*
 * Data movement of the Q-network's im2col backend, compiled (the Python side is
 * csweep_mj/agents/qnet.py; its matrix products stay in torch).
 *
 * Two operations, each over n_batch independent maps (member x sample):
 *
 *   gather_sum:       every output row is a bias plus the sum of a fixed list of input rows (a
 *                     precomputed table, padded with -1), optionally followed by a ReLU. It is
 *                     every data movement of the network: a convolution's patches (lists of one
 *                     row, or none in the padding; single values for the planar observations),
 *                     a transposed convolution's sum of overlapping products, the nearest
 *                     upsampling folded into the last one, and each of their gradients (the
 *                     same tables built the other way round). Summing by output row avoids the
 *                     read-modify-write chains of a scatter-add.
 *   maxpool_forward / maxpool_backward: kernel = stride pooling of channels-last maps, keeping
 *                     the position of each maximum within its map (the first one in
 *                     row-major window order; NaN wins) for the backward pass.
 *
 * Every destination is contiguous. The loops run in a fixed order, so results are bit-identical
 * from run to run. Pointers arrive as integers (torch's data_ptr()); the Python side checks
 * dtypes, shapes and contiguity before calling.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <stdint.h>
#include <string.h>

/*
 * gather_sum: dst[b, j, :] = bias[b / batch_per_bias] + sum over i < width of
 * src[b, table[j, i], :], skipping table entries < 0 (no bias: bias == 0), then ReLU if asked.
 */
static PyObject *gather_sum(PyObject *self, PyObject *args) {
    Py_ssize_t dst_addr, src_addr, table_addr, bias_addr;
    Py_ssize_t n_batch, n_rows, width, row_len, src_rows, batch_per_bias;
    int relu;
    if (!PyArg_ParseTuple(args, "nnnnnnnnnni", &dst_addr, &src_addr, &table_addr, &bias_addr,
                          &n_batch, &n_rows, &width, &row_len, &src_rows, &batch_per_bias,
                          &relu)) {
        return NULL;
    }
    float *dst = (float *)dst_addr;
    const float *src = (const float *)src_addr;
    const int32_t *table = (const int32_t *)table_addr;
    const float *bias = (const float *)bias_addr;
    for (Py_ssize_t b = 0; b < n_batch; b++) {
        const float *in = src + b * src_rows * row_len;
        const float *b_row = bias != NULL ? bias + (b / batch_per_bias) * row_len : NULL;
        if (row_len == 1 && width == 1 && b_row == NULL) {
            /* A plain gather of single values (the first layer's patches). */
            for (Py_ssize_t j = 0; j < n_rows; j++) {
                const int32_t from = table[j];
                dst[j] = from >= 0 ? in[from] : 0.0f;
            }
        } else if (row_len == 1) {
            for (Py_ssize_t j = 0; j < n_rows; j++) {
                const int32_t *entries = table + j * width;
                float total = b_row != NULL ? b_row[0] : 0.0f;
                for (Py_ssize_t i = 0; i < width; i++) {
                    if (entries[i] >= 0) {
                        total += in[entries[i]];
                    }
                }
                dst[j] = relu && !(total > 0.0f) ? 0.0f : total;
            }
        } else if (width == 1 && b_row == NULL && !relu) {
            /* A plain gather of rows (a convolution's patches). */
            for (Py_ssize_t j = 0; j < n_rows; j++) {
                float *out = dst + j * row_len;
                if (table[j] >= 0) {
                    memcpy(out, in + (Py_ssize_t)table[j] * row_len,
                           (size_t)row_len * sizeof(float));
                } else {
                    memset(out, 0, (size_t)row_len * sizeof(float));
                }
            }
        } else {
            for (Py_ssize_t j = 0; j < n_rows; j++) {
                const int32_t *entries = table + j * width;
                float *out = dst + j * row_len;
                if (b_row != NULL) {
                    memcpy(out, b_row, (size_t)row_len * sizeof(float));
                } else {
                    memset(out, 0, (size_t)row_len * sizeof(float));
                }
                for (Py_ssize_t i = 0; i < width; i++) {
                    if (entries[i] < 0) {
                        continue;
                    }
                    const float *row = in + (Py_ssize_t)entries[i] * row_len;
                    for (Py_ssize_t c = 0; c < row_len; c++) {
                        out[c] += row[c];
                    }
                }
                if (relu) {
                    for (Py_ssize_t c = 0; c < row_len; c++) {
                        out[c] = out[c] > 0.0f ? out[c] : 0.0f;
                    }
                }
            }
        }
        dst += n_rows * row_len;
    }
    Py_RETURN_NONE;
}

static PyObject *maxpool_forward(PyObject *self, PyObject *args) {
    Py_ssize_t dst_addr, argmax_addr, src_addr, n_batch, height, width, channels, pool;
    if (!PyArg_ParseTuple(args, "nnnnnnnn", &dst_addr, &argmax_addr, &src_addr, &n_batch,
                          &height, &width, &channels, &pool)) {
        return NULL;
    }
    float *dst = (float *)dst_addr;
    int32_t *argmax = (int32_t *)argmax_addr;
    const float *src = (const float *)src_addr;
    const Py_ssize_t h_out = height / pool, w_out = width / pool;
    for (Py_ssize_t b = 0; b < n_batch; b++) {
        const Py_ssize_t base = b * height * width * channels;
        for (Py_ssize_t oy = 0; oy < h_out; oy++) {
            for (Py_ssize_t ox = 0; ox < w_out; ox++) {
                /* The window's first cell, then every other cell, all channels at once. */
                const Py_ssize_t first = base + (oy * pool * width + ox * pool) * channels;
                for (Py_ssize_t c = 0; c < channels; c++) {
                    dst[c] = src[first + c];
                    argmax[c] = (int32_t)(first - base + c);
                }
                for (Py_ssize_t dy = 0; dy < pool; dy++) {
                    for (Py_ssize_t dx = (dy == 0); dx < pool; dx++) {
                        const Py_ssize_t cell = ((oy * pool + dy) * width + ox * pool + dx);
                        const float *row = src + base + cell * channels;
                        for (Py_ssize_t c = 0; c < channels; c++) {
                            /* !(v <= best): larger values win, and so does NaN, as in torch. */
                            const int wins = !(row[c] <= dst[c]);
                            dst[c] = wins ? row[c] : dst[c];
                            argmax[c] = wins ? (int32_t)(cell * channels + c) : argmax[c];
                        }
                    }
                }
                dst += channels;
                argmax += channels;
            }
        }
    }
    Py_RETURN_NONE;
}

static PyObject *maxpool_backward(PyObject *self, PyObject *args) {
    Py_ssize_t grad_in_addr, grad_out_addr, argmax_addr, n_batch, in_size, out_size;
    if (!PyArg_ParseTuple(args, "nnnnnn", &grad_in_addr, &grad_out_addr, &argmax_addr, &n_batch,
                          &in_size, &out_size)) {
        return NULL;
    }
    float *grad_in = (float *)grad_in_addr;
    const float *grad_out = (const float *)grad_out_addr;
    const int32_t *argmax = (const int32_t *)argmax_addr;
    memset(grad_in, 0, (size_t)(n_batch * in_size) * sizeof(float));
    for (Py_ssize_t b = 0; b < n_batch; b++) {
        for (Py_ssize_t j = 0; j < out_size; j++) {
            grad_in[argmax[j]] += grad_out[j];
        }
        grad_in += in_size;
        grad_out += out_size;
        argmax += out_size;
    }
    Py_RETURN_NONE;
}

static PyMethodDef methods[] = {
    {"gather_sum", gather_sum, METH_VARARGS,
     "gather_sum(dst, src, table, bias, n_batch, n_rows, width, row_len, src_rows, "
     "batch_per_bias, relu): dst[b, j] = bias + sum of the src rows table[j, :] (see the source)."},
    {"maxpool_forward", maxpool_forward, METH_VARARGS,
     "maxpool_forward(dst, argmax, src, n_batch, height, width, channels, pool)."},
    {"maxpool_backward", maxpool_backward, METH_VARARGS,
     "maxpool_backward(grad_in, grad_out, argmax, n_batch, in_size, out_size)."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_qnet_kernels",
    "Compiled data movement of the Q-network's im2col backend.", -1, methods,
};

PyMODINIT_FUNC PyInit__qnet_kernels(void) { return PyModule_Create(&module); }
