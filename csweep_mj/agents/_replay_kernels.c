/*
 * The replay buffer's decoding of its compact states into observation grids, compiled (the
 * Python side is ReplayBuffer in csweep_mj/agents/r_learning.py).
 *
 * A stored state is the index of its static part (the obstacle channel, kept once per map),
 * the robot's cell and its remaining channels (float32 or float16 rows of cells). Decoding
 * writes, for each drawn slot, the obstacle row, a one-hot robot row and the remaining rows,
 * straight into the caller's float32 array (the network's input batch): one pass, no
 * temporaries. float16 values widen exactly, as numpy widens them. Arrays arrive as contiguous
 * buffers of the dtypes the Python side keeps; sizes and indices are checked here.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <stdint.h>
#include <string.h>

/* The float32 value of IEEE half-precision bits (exact; NaN payloads kept, as numpy does). */
static float half_to_float(uint16_t h) {
    const uint32_t sign = (uint32_t)(h & 0x8000u) << 16;
    uint32_t exponent = (h >> 10) & 0x1fu, mantissa = h & 0x3ffu, bits;
    if (exponent == 0x1fu) {
        bits = sign | 0x7f800000u | (mantissa << 13);
    } else if (exponent != 0) {
        bits = sign | ((exponent + 112u) << 23) | (mantissa << 13);
    } else if (mantissa == 0) {
        bits = sign;
    } else {
        /* Subnormal: shift the mantissa up to its leading one. */
        exponent = 113u;
        while ((mantissa & 0x400u) == 0) {
            mantissa <<= 1;
            exponent--;
        }
        bits = sign | (exponent << 23) | ((mantissa & 0x3ffu) << 13);
    }
    float value;
    memcpy(&value, &bits, sizeof(value));
    return value;
}

static PyObject *decode(PyObject *self, PyObject *args) {
    Py_buffer out_buf, obstacles_buf, static_buf, robot_buf, dynamic_buf, slots_buf;
    Py_ssize_t channels, cells;
    int half;
    if (!PyArg_ParseTuple(args, "w*nny*y*y*y*iy*", &out_buf, &channels, &cells, &obstacles_buf,
                          &static_buf, &robot_buf, &dynamic_buf, &half, &slots_buf)) {
        return NULL;
    }
    const Py_ssize_t n = slots_buf.len / (Py_ssize_t)sizeof(int64_t);
    const Py_ssize_t rest = (channels - 2) * cells; /* values of the remaining channels */
    const Py_ssize_t slots_held = static_buf.len / (Py_ssize_t)sizeof(int32_t);
    const Py_ssize_t maps = obstacles_buf.len / (cells * (Py_ssize_t)sizeof(float));
    const int64_t *slots = slots_buf.buf;
    const int32_t *static_id = static_buf.buf, *robot = robot_buf.buf;
    int fits = channels >= 2 && cells > 0 &&
               out_buf.len == n * channels * cells * (Py_ssize_t)sizeof(float) &&
               robot_buf.len == static_buf.len &&
               dynamic_buf.len == slots_held * rest * (half ? 2 : 4);
    for (Py_ssize_t b = 0; fits && b < n; b++) {
        fits = slots[b] >= 0 && slots[b] < slots_held && static_id[slots[b]] >= 0 &&
               static_id[slots[b]] < maps && robot[slots[b]] >= 0 && robot[slots[b]] < cells;
    }
    if (fits) {
        float *out = out_buf.buf;
        const float *obstacles = obstacles_buf.buf;
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t b = 0; b < n; b++) {
            const int64_t slot = slots[b];
            float *obs = out + b * channels * cells;
            memcpy(obs, obstacles + (Py_ssize_t)static_id[slot] * cells,
                   (size_t)cells * sizeof(float));
            memset(obs + cells, 0, (size_t)cells * sizeof(float));
            obs[cells + robot[slot]] = 1.0f;
            if (half) {
                const uint16_t *from = (const uint16_t *)dynamic_buf.buf + slot * rest;
                for (Py_ssize_t i = 0; i < rest; i++) {
                    obs[2 * cells + i] = half_to_float(from[i]);
                }
            } else {
                memcpy(obs + 2 * cells, (const float *)dynamic_buf.buf + slot * rest,
                       (size_t)rest * sizeof(float));
            }
        }
        Py_END_ALLOW_THREADS
    }
    Py_buffer *held[] = {&out_buf, &obstacles_buf, &static_buf, &robot_buf, &dynamic_buf,
                         &slots_buf};
    for (size_t i = 0; i < sizeof(held) / sizeof(held[0]); i++) {
        PyBuffer_Release(held[i]);
    }
    if (!fits) {
        PyErr_SetString(PyExc_ValueError,
                        "decode: arrays of the wrong sizes or indices out of range");
        return NULL;
    }
    Py_RETURN_NONE;
}

static PyMethodDef methods[] = {
    {"decode", decode, METH_VARARGS,
     "decode(out, channels, cells, obstacles, static_id, robot, dynamic, half, slots): the "
     "states of slots (int64) into out (len(slots), channels, cells) float32."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_replay_kernels",
    "The replay buffer's state decoding, compiled.", -1, methods,
};

PyMODINIT_FUNC PyInit__replay_kernels(void) { return PyModule_Create(&module); }
