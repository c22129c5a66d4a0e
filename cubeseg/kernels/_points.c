/*
 * cubeseg.kernels._points: the per-point kernels of the spherical, cubemap and reproject stages, in C
 * (a CPython extension, built by `pip install`; see setup.py and cubeseg/kernels/__init__.py).
 *
 * Why C: the kernels start in microseconds, and every stage of the DAG is a new process.
 * The same kernels compiled by numba were as fast per point but cost about 0.6 s CPU of
 * start-up in each job (numba's import and loading its cache), which missed the projection
 * goal (docs/projection.md, "Implementation").
 *
 * Every function releases the GIL while it loops: the Python wrappers in
 * cubeseg/kernels/__init__.py split the three parallel kernels into index or face ranges and
 * run them on a thread pool.
 * Floating point: built with -ffp-contract=off, so no FMA changes a rounding; the results
 * are bit for bit those of the numpy expressions they replace (tests/test_kernels.py).
 *
 * Inputs are any buffer (numpy arrays); the Python wrappers check dtypes and shapes, and
 * these functions check buffer sizes again so that a wrong call raises instead of
 * reading or writing out of bounds.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

#define BLOCK 512 /* records per block of the unpack pass: 512 x 41 B stays in L1/L2 */

#if defined(_MSC_VER) && !defined(__clang__)
#define restrict __restrict /* MSVC's C mode knows restrict only with /std:c11 */
#endif

/* ---------------------------------------------------------------------------------- */
/* buffer helpers                                                                      */
/* ---------------------------------------------------------------------------------- */

typedef struct {
    Py_buffer view;
    int held;
} buf_t;

static void release(buf_t *b) {
    if (b->held) {
        PyBuffer_Release(&b->view);
        b->held = 0;
    }
}

/* A C-contiguous buffer of exactly n items of itemsize bytes (writable if asked). */
static int get_contig(PyObject *obj, buf_t *b, Py_ssize_t n, Py_ssize_t itemsize, int writable,
                      const char *name) {
    int flags = PyBUF_C_CONTIGUOUS | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, &b->view, flags) < 0) {
        return -1;
    }
    b->held = 1;
    if (b->view.len != n * itemsize) {
        PyErr_Format(PyExc_ValueError, "%s: expected %zd bytes (%zd items of %zd), got %zd", name,
                     n * itemsize, n, itemsize, b->view.len);
        release(b);
        return -1;
    }
    return 0;
}

/* A 1-D strided integer buffer of n items (n == 0 allowed: "absent").
 * *kind is 1 for signed, 0 for unsigned; *size the item size in bytes. */
static int get_strided_int(PyObject *obj, buf_t *b, Py_ssize_t n, int *kind, int *size,
                           const char *name) {
    if (PyObject_GetBuffer(obj, &b->view, PyBUF_STRIDED_RO | PyBUF_FORMAT) < 0) {
        return -1;
    }
    b->held = 1;
    if (b->view.ndim != 1 || b->view.shape[0] != n) {
        PyErr_Format(PyExc_ValueError, "%s: expected a 1-D buffer of %zd items", name, n);
        release(b);
        return -1;
    }
    const char *f = b->view.format ? b->view.format : "B";
    if (*f == '@' || *f == '=' || *f == '<' || *f == '>' || *f == '!') {
#if PY_LITTLE_ENDIAN
        int ok = (*f != '>' && *f != '!');
#else
        int ok = (*f != '<');
#endif
        if (!ok) {
            PyErr_Format(PyExc_ValueError, "%s: non-native byte order (%s)", name,
                         b->view.format);
            release(b);
            return -1;
        }
        f++;
    }
    if (f[0] == '\0' || f[1] != '\0' || strchr("bBhHiIlLqQ", f[0]) == NULL) {
        PyErr_Format(PyExc_ValueError, "%s: expected an integer buffer, got format %s", name,
                     b->view.format);
        release(b);
        return -1;
    }
    *kind = (f[0] >= 'a' && f[0] <= 'z');
    *size = (int)b->view.itemsize;
    if (!(*size == 1 || *size == 2 || *size == 4 || *size == 8)) {
        PyErr_Format(PyExc_ValueError, "%s: unsupported item size %d", name, *size);
        release(b);
        return -1;
    }
    return 0;
}

/* m items of a strided integer field, from item j0 on, into tmp (as int64). */
static void read_block(const buf_t *b, int kind, int size, Py_ssize_t j0, Py_ssize_t m,
                       int64_t *tmp) {
    const char *p = (const char *)b->view.buf + j0 * b->view.strides[0];
    Py_ssize_t s = b->view.strides[0];
    Py_ssize_t j;
#define READ_AS(T)                          \
    for (j = 0; j < m; j++) {               \
        T v;                                \
        memcpy(&v, p + j * s, sizeof(T));   \
        tmp[j] = (int64_t)v;                \
    }
    switch (size * 2 + kind) {
        case 2: READ_AS(uint8_t); break;
        case 3: READ_AS(int8_t); break;
        case 4: READ_AS(uint16_t); break;
        case 5: READ_AS(int16_t); break;
        case 8: READ_AS(uint32_t); break;
        case 9: READ_AS(int32_t); break;
        case 16: READ_AS(uint64_t); break;
        default: READ_AS(int64_t); break;
    }
#undef READ_AS
}

/* ---------------------------------------------------------------------------------- */
/* unpack: LAS point records (strided field views) -> contiguous arrays, one pass      */
/* ---------------------------------------------------------------------------------- */

PyDoc_STRVAR(unpack_doc,
             "unpack(X, Y, Z, scale, offset, R, G, B, inten_in, e1_in, e2_in,\n"
             "       x, y, z, rgb, inten, e1, e2) -> peak colour value\n\n"
             "X, Y, Z: int32 field views (n,); scale, offset: 3 float64; R, G, B, inten_in:\n"
             "uint16 views of n or 0 items (absent); e1_in, e2_in: integer views (n or 0).\n"
             "x, y, z: float64 (n,) out (X * scale + offset); rgb: uint8 (2, 3, n) or empty, the\n"
             "high (rgb[0]) and low (rgb[1]) bytes of the colour;\n"
             "inten: float32 (n or 0); e1: uint8 (n or 0); e2: int32 (n or 0).");

static PyObject *unpack(PyObject *self, PyObject *args) {
    PyObject *o[18];
    if (!PyArg_ParseTuple(args, "OOOOOOOOOOOOOOOOOO", &o[0], &o[1], &o[2], &o[3], &o[4], &o[5],
                          &o[6], &o[7], &o[8], &o[9], &o[10], &o[11], &o[12], &o[13], &o[14],
                          &o[15], &o[16], &o[17])) {
        return NULL;
    }
    buf_t in[9]; /* X Y Z R G B inten e1 e2 */
    memset(in, 0, sizeof in);
    int kind[9], size[9];
    buf_t sc = {0}, off = {0}, x = {0}, y = {0}, z = {0}, rgb = {0}, it = {0}, e1 = {0},
          e2 = {0};
    PyObject *result = NULL;
    static const char *names[9] = {"X", "Y", "Z", "R", "G", "B", "inten_in", "e1_in", "e2_in"};
    Py_ssize_t n = PyObject_Length(o[0]); /* X; its shape is checked below */
    if (n < 0) {
        return NULL;
    }
    int has[9];
    for (int k = 0; k < 9; k++) {
        PyObject *obj = o[k < 3 ? k : k + 2];
        Py_ssize_t len = PyObject_Length(obj);
        if (len < 0) {
            goto done;
        }
        has[k] = (len == n);
        if (k < 3 && !has[k]) {
            PyErr_Format(PyExc_ValueError, "%s: expected %zd items", names[k], n);
            goto done;
        }
        if (get_strided_int(obj, &in[k], has[k] ? n : 0, &kind[k], &size[k], names[k]) < 0) {
            goto done;
        }
        if (k < 3 && !(size[k] == 4 && kind[k] == 1)) {
            PyErr_Format(PyExc_ValueError, "%s: expected int32", names[k]);
            goto done;
        }
        if (k >= 3 && k < 7 && has[k] && !(size[k] == 2 && kind[k] == 0)) {
            PyErr_Format(PyExc_ValueError, "%s: expected uint16", names[k]);
            goto done;
        }
    }
    if (has[3] != has[4] || has[3] != has[5]) {
        PyErr_SetString(PyExc_ValueError, "R, G, B: all present or all absent");
        goto done;
    }
    if (get_contig(o[3], &sc, 3, 8, 0, "scale") < 0 || get_contig(o[4], &off, 3, 8, 0, "offset") < 0 ||
        get_contig(o[11], &x, n, 8, 1, "x") < 0 || get_contig(o[12], &y, n, 8, 1, "y") < 0 ||
        get_contig(o[13], &z, n, 8, 1, "z") < 0 ||
        get_contig(o[14], &rgb, has[3] ? 6 * n : 0, 1, 1, "rgb") < 0 ||
        get_contig(o[15], &it, has[6] ? n : 0, 4, 1, "inten") < 0 ||
        get_contig(o[16], &e1, has[7] ? n : 0, 1, 1, "e1") < 0 ||
        get_contig(o[17], &e2, has[8] ? n : 0, 4, 1, "e2") < 0) {
        goto done;
    }
    uint16_t cmax = 0; /* the largest colour value */
    {
        double scale[3], add[3];
        memcpy(scale, sc.view.buf, sizeof scale);
        memcpy(add, off.view.buf, sizeof add);
        double *out[3] = {(double *)x.view.buf, (double *)y.view.buf, (double *)z.view.buf};
        uint8_t *c = (uint8_t *)rgb.view.buf;
        float *fi = (float *)it.view.buf;
        uint8_t *u1 = (uint8_t *)e1.view.buf;
        int32_t *i2 = (int32_t *)e2.view.buf;
        int64_t tmp[BLOCK];
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t j0 = 0; j0 < n; j0 += BLOCK) {
            Py_ssize_t m = n - j0 < BLOCK ? n - j0 : BLOCK;
            for (int k = 0; k < 3; k++) { /* int32 -> float64, laspy's X * scale + offset */
                const char *p = (const char *)in[k].view.buf + j0 * in[k].view.strides[0];
                const Py_ssize_t st = in[k].view.strides[0];
                const double sk = scale[k], ak = add[k];
                double *restrict d = out[k] + j0;
                for (Py_ssize_t j = 0; j < m; j++) {
                    int32_t v;
                    memcpy(&v, p + j * st, 4);
                    d[j] = (double)v * sk + ak;
                }
            }
            for (int k = 3; k < 7; k++) { /* uint16 colour (peak tracked) and intensity */
                if (!has[k]) {
                    continue;
                }
                const char *p = (const char *)in[k].view.buf + j0 * in[k].view.strides[0];
                const Py_ssize_t st = in[k].view.strides[0];
                if (k < 6) { /* high bytes to rgb[0, k - 3], low bytes to rgb[1, k - 3] */
                    uint8_t *restrict hi = c + (k - 3) * n + j0;
                    uint8_t *restrict lo = c + (k - 3 + 3) * n + j0;
                    uint16_t mx = cmax;
                    for (Py_ssize_t j = 0; j < m; j++) {
                        uint16_t v;
                        memcpy(&v, p + j * st, 2);
                        hi[j] = (uint8_t)(v >> 8);
                        lo[j] = (uint8_t)(v & 0xFF);
                        mx = v > mx ? v : mx;
                    }
                    cmax = mx;
                } else {
                    float *restrict d = fi + j0;
                    for (Py_ssize_t j = 0; j < m; j++) {
                        uint16_t v;
                        memcpy(&v, p + j * st, 2);
                        d[j] = (float)v;
                    }
                }
            }
            if (has[7]) { /* ground truth: any integer type, cast as numpy's astype does */
                read_block(&in[7], kind[7], size[7], j0, m, tmp);
                for (Py_ssize_t j = 0; j < m; j++) {
                    u1[j0 + j] = (uint8_t)tmp[j];
                }
            }
            if (has[8]) {
                read_block(&in[8], kind[8], size[8], j0, m, tmp);
                for (Py_ssize_t j = 0; j < m; j++) {
                    i2[j0 + j] = (int32_t)(uint32_t)(uint64_t)tmp[j];
                }
            }
        }
        Py_END_ALLOW_THREADS
    }
    result = PyLong_FromLong(cmax);
done:
    for (int k = 0; k < 9; k++) {
        release(&in[k]);
    }
    release(&sc); release(&off); release(&x); release(&y); release(&z);
    release(&rgb); release(&it); release(&e1); release(&e2);
    return result;
}

/* ---------------------------------------------------------------------------------- */
/* range_cos: range (float32) and z / range clipped to [-1, 1] (float64)               */
/* ---------------------------------------------------------------------------------- */

static PyObject *range_cos(PyObject *self, PyObject *args) {
    PyObject *ox, *oy, *oz, *orr, *oc;
    if (!PyArg_ParseTuple(args, "OOOOO", &ox, &oy, &oz, &orr, &oc)) {
        return NULL;
    }
    Py_ssize_t n = PyObject_Length(ox);
    if (n < 0) {
        return NULL;
    }
    buf_t x = {0}, y = {0}, z = {0}, r = {0}, c = {0};
    PyObject *result = NULL;
    if (get_contig(ox, &x, n, 8, 0, "x") < 0 || get_contig(oy, &y, n, 8, 0, "y") < 0 ||
        get_contig(oz, &z, n, 8, 0, "z") < 0 || get_contig(orr, &r, n, 4, 1, "r32") < 0 ||
        get_contig(oc, &c, n, 8, 1, "cos_polar") < 0) {
        goto done;
    }
    {
        const double *X = x.view.buf, *Y = y.view.buf, *Z = z.view.buf;
        float *R = r.view.buf;
        double *C = c.view.buf;
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t i = 0; i < n; i++) {
            double rr = sqrt(X[i] * X[i] + Y[i] * Y[i] + Z[i] * Z[i]); /* numpy's order */
            R[i] = (float)rr;
            double v = Z[i] / rr;
            if (v > 1.0) {
                v = 1.0;
            } else if (v < -1.0) {
                v = -1.0;
            }
            C[i] = v;
        }
        Py_END_ALLOW_THREADS
    }
    result = Py_NewRef(Py_None);
done:
    release(&x); release(&y); release(&z); release(&r); release(&c);
    return result;
}

/* ---------------------------------------------------------------------------------- */
/* assign: cube face and pixel of points lo..hi (the rules: cubemap.project_to_faces)   */
/* ---------------------------------------------------------------------------------- */

static PyObject *assign(PyObject *self, PyObject *args) {
    PyObject *ox, *oy, *oz, *ov, *om, *of, *op;
    double ca, sa;
    Py_ssize_t size, lo, hi;
    if (!PyArg_ParseTuple(args, "OOOOddOnOOnn", &ox, &oy, &oz, &ov, &ca, &sa, &om, &size, &of,
                          &op, &lo, &hi)) {
        return NULL;
    }
    Py_ssize_t n = PyObject_Length(ox);
    if (n < 0) {
        return NULL;
    }
    if (lo < 0 || hi > n || lo > hi || size < 1) {
        PyErr_SetString(PyExc_ValueError, "assign: bad range or size");
        return NULL;
    }
    buf_t x = {0}, y = {0}, z = {0}, v = {0}, fm = {0}, f = {0}, p = {0};
    PyObject *result = NULL;
    if (get_contig(ox, &x, n, 8, 0, "x") < 0 || get_contig(oy, &y, n, 8, 0, "y") < 0 ||
        get_contig(oz, &z, n, 8, 0, "z") < 0 || get_contig(ov, &v, n, 1, 0, "valid") < 0 ||
        get_contig(om, &fm, 6, 1, 0, "face_map") < 0 ||
        get_contig(of, &f, n, 1, 1, "out_face") < 0 ||
        get_contig(op, &p, n, 4, 1, "out_pixel") < 0) {
        goto done;
    }
    {
        const double *X = x.view.buf, *Y = y.view.buf, *Z = z.view.buf;
        const uint8_t *V = v.view.buf;
        const int8_t *M = fm.view.buf;
        int8_t *F = f.view.buf;
        int32_t *P = p.view.buf;
        const double S = (double)size;
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t i = lo; i < hi; i++) {
            F[i] = -1;
            P[i] = -1;
            if (!V[i]) {
                continue;
            }
            double xi = X[i], yi = Y[i];
            double xr = xi * ca + yi * sa;
            double yr = yi * ca - xi * sa;
            double zr = Z[i];
            double ax = fabs(xr), ay = fabs(yr), az = fabs(zr);
            double m;
            int full;
            /* first maximum: x before y before z; NaN fails every comparison */
            if (ax >= ay && ax >= az) {
                m = ax;
                full = xr > 0 ? 0 : 1;
            } else if (ay >= az) {
                m = ay;
                full = yr > 0 ? 2 : 3;
            } else {
                m = az;
                full = zr > 0 ? 4 : 5;
            }
            if (!(m > 0.0) || !(m < INFINITY)) {
                continue;
            }
            int fi = M[full];
            if (fi < 0) {
                continue;
            }
            double inv = 1.0 / m, u, w;
            switch (full) {
                case 0: u = -yr * inv; w = zr * inv; break; /* px: right -y, up +z */
                case 1: u = yr * inv; w = zr * inv; break;  /* nx: right +y, up +z */
                case 2: u = xr * inv; w = zr * inv; break;  /* py: right +x, up +z */
                case 3: u = -xr * inv; w = zr * inv; break; /* ny: right -x, up +z */
                case 4: u = yr * inv; w = xr * inv; break;  /* pz: right +y, up +x */
                default: u = -yr * inv; w = xr * inv; break; /* nz: right -y, up +x */
            }
            int64_t col = (int64_t)floor((u + 1.0) * 0.5 * S);
            int64_t row = (int64_t)floor((1.0 - w) * 0.5 * S);
            if (col < 0) {
                col = 0;
            } else if (col >= size) {
                col = size - 1;
            }
            if (row < 0) {
                row = 0;
            } else if (row >= size) {
                row = size - 1;
            }
            F[i] = (int8_t)fi;
            P[i] = (int32_t)(row * size + col);
        }
        Py_END_ALLOW_THREADS
    }
    result = Py_NewRef(Py_None);
done:
    release(&x); release(&y); release(&z); release(&v); release(&fm); release(&f); release(&p);
    return result;
}

/* ---------------------------------------------------------------------------------- */
/* raster: nearest point per pixel for the faces f_lo..f_hi of one chunk               */
/* ---------------------------------------------------------------------------------- */

static PyObject *raster(PyObject *self, PyObject *args) {
    PyObject *oface, *opix, *obits, *okey, *ocount, *osrc, *odst;
    Py_ssize_t start, n_faces, size, f_lo, f_hi, nc;
    if (!PyArg_ParseTuple(args, "OOOnnnOOOnOnn", &oface, &opix, &obits, &start, &n_faces, &size,
                          &okey, &ocount, &osrc, &nc, &odst, &f_lo, &f_hi)) {
        return NULL;
    }
    Py_ssize_t n = PyObject_Length(oface);
    if (n < 0) {
        return NULL;
    }
    if (size < 1 || n_faces < 0 || nc < 0 || f_lo < 0 || f_hi > n_faces || f_lo > f_hi ||
        start < 0) {
        PyErr_SetString(PyExc_ValueError, "raster: bad faces, size or start");
        return NULL;
    }
    Py_ssize_t npix = size * size;
    buf_t fa = {0}, pa = {0}, ba = {0}, ka = {0}, ca = {0}, sa = {0}, da = {0};
    PyObject *result = NULL;
    if (get_contig(oface, &fa, n, 1, 0, "face") < 0 || get_contig(opix, &pa, n, 4, 0, "pixel") < 0 ||
        get_contig(obits, &ba, n, 4, 0, "rbits") < 0 ||
        get_contig(okey, &ka, n_faces * npix, 8, 1, "key") < 0 ||
        get_contig(ocount, &ca, n_faces * npix, 4, 1, "count") < 0 ||
        get_contig(osrc, &sa, n * nc, 1, 0, "src") < 0 ||
        get_contig(odst, &da, n_faces * npix * nc, 1, 1, "dst") < 0) {
        goto done;
    }
    Py_ssize_t bad = 0;
    {
        const int8_t *F = fa.view.buf;
        const int32_t *P = pa.view.buf;
        const uint32_t *B = ba.view.buf;
        uint64_t *K = ka.view.buf;
        uint32_t *C = ca.view.buf;
        const uint8_t *src = sa.view.buf;
        uint8_t *dst = da.view.buf;
        const double inv = 1.0 / (double)size;
        Py_BEGIN_ALLOW_THREADS
        /* The raster is stored column-major per face (k = face * S * S + col * S + row): a
         * TLS sweeps vertical lines, so consecutive points fall in neighbouring rows of one
         * column and hit neighbouring memory instead of one cache line / page per point.
         * key[k] = (float32 bits of the range) << 32 | point index: for non-negative finite
         * floats the bit pattern orders like the value, so the smallest key is the nearest
         * point and, among exact range ties, the lowest index. */
        for (Py_ssize_t f = f_lo; f < f_hi; f++) {
            Py_ssize_t base = f * npix;
            for (Py_ssize_t i = 0; i < n; i++) {
                if (F[i] != f) {
                    continue;
                }
                uint32_t b = B[i];
                if (b >= 0x7F800000u) { /* negative, inf or NaN range */
                    continue;
                }
                int64_t p = P[i];
                if (p < 0 || p >= npix) {
                    bad++;
                    continue;
                }
                int64_t row = (int64_t)((double)p * inv);
                if (row * size > p) {
                    row -= 1;
                } else if ((row + 1) * size <= p) {
                    row += 1;
                }
                Py_ssize_t k = base + (p - row * size) * size + row;
                C[k] += 1;
                uint64_t kk = ((uint64_t)b << 32) | (uint64_t)(start + i);
                if (kk < K[k]) {
                    K[k] = kk;
                    for (Py_ssize_t c = 0; c < nc; c++) {
                        dst[k * nc + c] = src[i * nc + c];
                    }
                }
            }
        }
        Py_END_ALLOW_THREADS
    }
    result = PyLong_FromSsize_t(bad);
done:
    release(&fa); release(&pa); release(&ba); release(&ka); release(&ca); release(&sa);
    release(&da);
    return result;
}

/* ---------------------------------------------------------------------------------- */
/* finish: column-major keys -> row-major point index / depth / count                  */
/* ---------------------------------------------------------------------------------- */

static PyObject *finish(PyObject *self, PyObject *args) {
    PyObject *okey, *ocount, *oidx, *odep, *ocnt;
    Py_ssize_t n_faces, size;
    if (!PyArg_ParseTuple(args, "OOnnOOO", &okey, &ocount, &n_faces, &size, &oidx, &odep, &ocnt)) {
        return NULL;
    }
    if (size < 1 || n_faces < 0) {
        PyErr_SetString(PyExc_ValueError, "finish: bad faces or size");
        return NULL;
    }
    Py_ssize_t total = n_faces * size * size;
    buf_t ka = {0}, ca = {0}, ia = {0}, da = {0}, oa = {0};
    PyObject *result = NULL;
    if (get_contig(okey, &ka, total, 8, 0, "key") < 0 ||
        get_contig(ocount, &ca, total, 4, 0, "count") < 0 ||
        get_contig(oidx, &ia, total, 8, 1, "out_index") < 0 ||
        get_contig(odep, &da, total, 4, 1, "out_depth") < 0 ||
        get_contig(ocnt, &oa, total, 4, 1, "out_count") < 0) {
        goto done;
    }
    {
        const uint64_t *K = ka.view.buf;
        const uint32_t *C = ca.view.buf;
        int64_t *I = ia.view.buf;
        float *D = da.view.buf;
        uint32_t *O = oa.view.buf;
        const Py_ssize_t tile = 32, npix = size * size;
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t f = 0; f < n_faces; f++) {
            Py_ssize_t base = f * npix;
            for (Py_ssize_t r0 = 0; r0 < size; r0 += tile) {
                Py_ssize_t r1 = r0 + tile < size ? r0 + tile : size;
                for (Py_ssize_t c0 = 0; c0 < size; c0 += tile) {
                    Py_ssize_t c1 = c0 + tile < size ? c0 + tile : size;
                    for (Py_ssize_t col = c0; col < c1; col++) {
                        for (Py_ssize_t row = r0; row < r1; row++) {
                            Py_ssize_t k = base + col * size + row;
                            Py_ssize_t o = base + row * size + col;
                            uint64_t kk = K[k];
                            O[o] = C[k];
                            if (kk == UINT64_MAX) {
                                I[o] = -1;
                                D[o] = NAN;
                            } else {
                                uint32_t hi = (uint32_t)(kk >> 32);
                                float d;
                                memcpy(&d, &hi, 4);
                                I[o] = (int64_t)(kk & 0xFFFFFFFFu);
                                D[o] = d;
                            }
                        }
                    }
                }
            }
        }
        Py_END_ALLOW_THREADS
    }
    result = Py_NewRef(Py_None);
done:
    release(&ka); release(&ca); release(&ia); release(&da); release(&oa);
    return result;
}

/* ---------------------------------------------------------------------------------- */
/* gather: one view's pixel probabilities onto its points (reproject._reproject)       */
/* ---------------------------------------------------------------------------------- */

static PyObject *gather(PyObject *self, PyObject *args) {
    PyObject *of, *op, *orng, *oprob, *odep, *osum, *odir, *oview;
    Py_ssize_t n_faces, face_pixels;
    double factor;
    int use_depth;
    if (!PyArg_ParseTuple(args, "OOOOOdinnOOO", &of, &op, &orng, &oprob, &odep, &factor,
                          &use_depth, &n_faces, &face_pixels, &osum, &odir, &oview)) {
        return NULL;
    }
    Py_ssize_t n = PyObject_Length(of);
    if (n < 0) {
        return NULL;
    }
    if (n_faces < 0 || face_pixels < 1) {
        PyErr_SetString(PyExc_ValueError, "gather: bad faces or face_pixels");
        return NULL;
    }
    Py_ssize_t total = n_faces * face_pixels;
    buf_t fa = {0}, pa = {0}, ra = {0}, pr = {0}, de = {0}, sa = {0}, da = {0}, va = {0};
    PyObject *result = NULL;
    Py_ssize_t bad = 0;
    if (get_contig(of, &fa, n, 1, 0, "face") < 0 || get_contig(op, &pa, n, 4, 0, "pixel") < 0 ||
        get_contig(orng, &ra, n, 8, 0, "range") < 0 ||
        get_contig(oprob, &pr, total, 4, 0, "prob") < 0 ||
        get_contig(odep, &de, use_depth ? total : 0, 4, 0, "depth") < 0 ||
        get_contig(osum, &sa, n, 8, 1, "prob_sum") < 0 ||
        get_contig(odir, &da, n, 1, 1, "n_direct") < 0 ||
        get_contig(oview, &va, n, 1, 1, "n_views") < 0) {
        goto done;
    }
    {
        const int8_t *F = fa.view.buf;
        const int32_t *P = pa.view.buf;
        const double *R = ra.view.buf;
        const float *PR = pr.view.buf, *D = de.view.buf;
        double *S = sa.view.buf;
        uint8_t *ND = da.view.buf, *NV = va.view.buf;
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t i = 0; i < n; i++) {
            int8_t f = F[i];
            if (f < 0) {
                continue;
            }
            int32_t p = P[i];
            if (f >= n_faces || p < 0 || p >= face_pixels) {
                bad++;
                continue;
            }
            Py_ssize_t k = (Py_ssize_t)f * face_pixels + p;
            float pv = PR[k];
            int ok = isfinite(pv);
            if (use_depth) {
                double dv = (double)D[k] * factor; /* numpy: float64(depth) * factor */
                ok = ok && (R[i] <= dv);
            }
            NV[i] += 1;
            if (ok) {
                S[i] += (double)pv;
                ND[i] += 1;
            }
        }
        Py_END_ALLOW_THREADS
    }
    result = PyLong_FromSsize_t(bad);
done:
    release(&fa); release(&pa); release(&ra); release(&pr); release(&de); release(&sa);
    release(&da); release(&va);
    return result;
}

/* ---------------------------------------------------------------------------------- */
/* count_keys / place: the two passes of a counting sort (pointcloud.arrays.grouped)    */
/* ---------------------------------------------------------------------------------- */

static PyObject *count_keys(PyObject *self, PyObject *args) {
    PyObject *ok, *oc;
    if (!PyArg_ParseTuple(args, "OO", &ok, &oc)) {
        return NULL;
    }
    Py_ssize_t n = PyObject_Length(ok), n_keys = PyObject_Length(oc);
    if (n < 0 || n_keys < 0) {
        return NULL;
    }
    buf_t ka = {0}, ca = {0};
    PyObject *result = NULL;
    Py_ssize_t bad = 0;
    if (get_contig(ok, &ka, n, 8, 0, "keys") < 0 || get_contig(oc, &ca, n_keys, 8, 1, "counts") < 0) {
        goto done;
    }
    {
        const int64_t *K = ka.view.buf;
        int64_t *C = ca.view.buf;
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t i = 0; i < n; i++) {
            int64_t k = K[i];
            if (k < 0 || k >= n_keys) {
                bad++;
                continue;
            }
            C[k]++;
        }
        Py_END_ALLOW_THREADS
    }
    result = PyLong_FromSsize_t(bad);
done:
    release(&ka); release(&ca);
    return result;
}

static PyObject *place(PyObject *self, PyObject *args) {
    PyObject *oi, *ok, *of, *oe, *oo;
    Py_ssize_t itemsize;
    if (!PyArg_ParseTuple(args, "OOOOOn", &oi, &ok, &of, &oe, &oo, &itemsize)) {
        return NULL;
    }
    if (itemsize != 4 && itemsize != 8) {
        PyErr_SetString(PyExc_ValueError, "place: items must be int32 or int64");
        return NULL;
    }
    Py_ssize_t n = PyObject_Length(ok), n_keys = PyObject_Length(of), m = PyObject_Length(oo);
    if (n < 0 || n_keys < 0 || m < 0) {
        return NULL;
    }
    buf_t ia = {0}, ka = {0}, fa = {0}, ea = {0}, oa = {0};
    PyObject *result = NULL;
    Py_ssize_t bad = 0;
    if (get_contig(oi, &ia, n, itemsize, 0, "items") < 0 || get_contig(ok, &ka, n, 8, 0, "keys") < 0 ||
        get_contig(of, &fa, n_keys, 8, 1, "free") < 0 ||
        get_contig(oe, &ea, n_keys, 8, 0, "end") < 0 ||
        get_contig(oo, &oa, m, itemsize, 1, "order") < 0) {
        goto done;
    }
    {
        const int64_t *K = ka.view.buf;
        int64_t *F = fa.view.buf;
        const int64_t *E = ea.view.buf;
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t i = 0; i < n; i++) {
            int64_t k = K[i];
            if (k < 0 || k >= n_keys || F[k] < 0 || F[k] >= E[k] || F[k] >= m) {
                bad++;
                continue;
            }
            int64_t at = F[k]++;
            if (itemsize == 4) {
                ((int32_t *)oa.view.buf)[at] = ((const int32_t *)ia.view.buf)[i];
            } else {
                ((int64_t *)oa.view.buf)[at] = ((const int64_t *)ia.view.buf)[i];
            }
        }
        Py_END_ALLOW_THREADS
    }
    result = PyLong_FromSsize_t(bad);
done:
    release(&ia); release(&ka); release(&fa); release(&ea); release(&oa);
    return result;
}

/* ---------------------------------------------------------------------------------- */
/* copy_column / record_stats: the labelled LAZ's stand-in records (io.lazsplice)       */
/* ---------------------------------------------------------------------------------- */

#define MAX_COLUMNS 16

static PyObject *copy_columns(PyObject *self, PyObject *args) {
    /* copy_columns(dst, d_stride, n, columns): columns a sequence of
     * (d_off, src, s_stride, s_off, width, mask); each row of dst filled in one go */
    PyObject *od, *ocols;
    Py_ssize_t n, d_stride;
    if (!PyArg_ParseTuple(args, "OnnO", &od, &d_stride, &n, &ocols)) {
        return NULL;
    }
    PyObject *cols = PySequence_Fast(ocols, "copy_columns: columns must be a sequence");
    if (cols == NULL) {
        return NULL;
    }
    Py_ssize_t nc = PySequence_Fast_GET_SIZE(cols);
    Py_buffer dv;
    Py_buffer sv[MAX_COLUMNS];
    Py_ssize_t d_off[MAX_COLUMNS], s_stride[MAX_COLUMNS], s_off[MAX_COLUMNS], width[MAX_COLUMNS];
    int mask[MAX_COLUMNS];
    int held = 0, have_dst = 0;
    PyObject *result = NULL;
    if (nc > MAX_COLUMNS || n < 0 || d_stride < 1) {
        PyErr_SetString(PyExc_ValueError, "copy_columns: at most 16 columns, n >= 0, stride >= 1");
        goto done;
    }
    if (PyObject_GetBuffer(od, &dv, PyBUF_C_CONTIGUOUS | PyBUF_WRITABLE) < 0) {
        goto done;
    }
    have_dst = 1;
    if (n > 0 && (n - 1) * d_stride + d_stride > dv.len) {
        PyErr_SetString(PyExc_ValueError, "copy_columns: dst is too short");
        goto done;
    }
    for (Py_ssize_t c = 0; c < nc; c++) {
        PyObject *src;
        if (!PyArg_ParseTuple(PySequence_Fast_GET_ITEM(cols, c), "nOnnni", &d_off[c], &src,
                              &s_stride[c], &s_off[c], &width[c], &mask[c])) {
            goto done;
        }
        if (width[c] < 1 || d_off[c] < 0 || s_off[c] < 0 || d_off[c] + width[c] > d_stride ||
            s_stride[c] < s_off[c] + width[c]) {
            PyErr_Format(PyExc_ValueError, "copy_columns: column %zd: bad width, stride or offset",
                         c);
            goto done;
        }
        if (PyObject_GetBuffer(src, &sv[c], PyBUF_C_CONTIGUOUS) < 0) {
            goto done;
        }
        held++;
        if (n > 0 && (n - 1) * s_stride[c] + s_off[c] + width[c] > sv[c].len) {
            PyErr_Format(PyExc_ValueError, "copy_columns: column %zd: src is too short", c);
            goto done;
        }
    }
    {
        uint8_t *D = dv.buf;
        const uint8_t *S[MAX_COLUMNS];
        for (Py_ssize_t c = 0; c < nc; c++) {
            S[c] = (const uint8_t *)sv[c].buf + s_off[c];
        }
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t i = 0; i < n; i++) {
            uint8_t *row = D + i * d_stride;
            for (Py_ssize_t c = 0; c < nc; c++) {
                const uint8_t *from = S[c] + i * s_stride[c];
                if (width[c] == 1) {
                    row[d_off[c]] = from[0] & (uint8_t)mask[c];
                } else {
                    memcpy(row + d_off[c], from, (size_t)width[c]);
                }
            }
        }
        Py_END_ALLOW_THREADS
    }
    result = Py_None;
    Py_INCREF(result);
done:
    for (int c = 0; c < held; c++) {
        PyBuffer_Release(&sv[c]);
    }
    if (have_dst) {
        PyBuffer_Release(&dv);
    }
    Py_DECREF(cols);
    return result;
}

static PyObject *record_stats(PyObject *self, PyObject *args) {
    PyObject *orec, *oout;
    Py_ssize_t n, size;
    if (!PyArg_ParseTuple(args, "OnnO", &orec, &n, &size, &oout)) {
        return NULL;
    }
    if (n < 1 || size < 17) {
        PyErr_SetString(PyExc_ValueError, "record_stats: needs >= 1 record of >= 17 bytes");
        return NULL;
    }
    buf_t ra = {0}, oa = {0};
    PyObject *result = NULL;
    if (get_contig(orec, &ra, n, size, 0, "records") < 0 ||
        get_contig(oout, &oa, 24, 8, 1, "stats") < 0) {
        goto done;
    }
    {
        const uint8_t *R = ra.view.buf;
        int64_t *O = oa.view.buf;
        int32_t lo[3], hi[3];
        int64_t returns[16] = {0};
        uint8_t clo = 255, chi = 0;
        for (int a = 0; a < 3; a++) {
            memcpy(&lo[a], R + 4 * a, 4);
            hi[a] = lo[a];
        }
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t i = 0; i < n; i++) {
            const uint8_t *r = R + i * size;
            for (int a = 0; a < 3; a++) {
                int32_t v;
                memcpy(&v, r + 4 * a, 4);
                lo[a] = v < lo[a] ? v : lo[a];
                hi[a] = v > hi[a] ? v : hi[a];
            }
            returns[r[14] & 0x0F]++;
            clo = r[16] < clo ? r[16] : clo;
            chi = r[16] > chi ? r[16] : chi;
        }
        Py_END_ALLOW_THREADS
        for (int a = 0; a < 3; a++) {
            O[2 * a] = lo[a];
            O[2 * a + 1] = hi[a];
        }
        for (int k = 0; k < 16; k++) {
            O[6 + k] = returns[k];
        }
        O[22] = clo;
        O[23] = chi;
    }
    result = Py_None;
    Py_INCREF(result);
done:
    release(&ra); release(&oa);
    return result;
}

/* ---------------------------------------------------------------------------------- */
/* kd_build / kd_query: exact k nearest neighbours in 3-D (reproject's hidden points)   */
/* ---------------------------------------------------------------------------------- */
/* A k-d tree over n points: node 0 holds positions [0, n); a node i holding [lo, hi) with
 * more than `leaf` points (and i < the nodes' count) splits them along the longest side of
 * its box (the points' box at the root, cut at each split below) near their median
 * (kd_partition), at position mid[i]: left child 2i+1
 * holds [lo, mid) (coordinates <= split[i]), right child 2i+2 holds [mid, hi) (coordinates
 * >= split[i]). kd_build sorts the points themselves
 * (`tree`, the caller's copy) into tree positions, `order` alongside (each position's index
 * among the points given), so that a node's points are contiguous. Distances are those of
 * sqrt(dx*dx + dy*dy + dz*dz) in double, summed in x, y, z order (no FMA). */

static inline void kd_swap(double *T, int64_t *O, int64_t i, int64_t j) {
    double *a = T + 3 * i, *b = T + 3 * j;
    double t0 = a[0], t1 = a[1], t2 = a[2];
    a[0] = b[0]; a[1] = b[1]; a[2] = b[2];
    b[0] = t0; b[1] = t1; b[2] = t2;
    int64_t t = O[i]; O[i] = O[j]; O[j] = t;
}

static void kd_select(double *T, int64_t *O, int64_t lo, int64_t hi, int64_t kth, int d) {
    /* nth_element on the points themselves (rows of T, with O alongside): row kth holds
     * the point of rank kth along axis d among rows [lo, hi), smaller or equal ones before
     * it, greater or equal ones after it */
    while (hi - lo > 1) {
        int64_t a = lo, b = hi - 1, m = lo + (hi - lo) / 2;
        double va = T[3 * a + d], vb = T[3 * b + d], vm = T[3 * m + d];
        double pivot = va < vb ? (vm < va ? va : (vm < vb ? vm : vb))
                               : (vm < vb ? vb : (vm < va ? vm : va));
        int64_t i = lo, j = hi - 1;
        while (i <= j) {
            while (T[3 * i + d] < pivot) i++;
            while (T[3 * j + d] > pivot) j--;
            if (i <= j) {
                kd_swap(T, O, i, j);
                i++; j--;
            }
        }
        if (kth <= j) {
            hi = j + 1;
        } else if (kth >= i) {
            lo = i;
        } else {
            return; /* between j and i: equal to the pivot */
        }
    }
}

static int64_t kd_partition(double *T, int64_t *O, int64_t lo, int64_t hi, int d, double *value) {
    /* split rows [lo, hi) along axis d near their middle: the median of a sample of at most
     * 63 of them as the pivot, one Hoare pass; returns mid with rows [lo, mid) <= *value
     * <= rows [mid, hi), lo < mid < hi (an exact median where the sample's fails) */
    int64_t n = hi - lo, want = lo + n / 2;
    double sample[63];
    int s = n < 63 ? (int)n : 63;
    for (int t = 0; t < s; t++) {
        double x = T[3 * (lo + (int64_t)t * n / s) + d];
        int u = t - 1;
        while (u >= 0 && sample[u] > x) {
            sample[u + 1] = sample[u];
            u--;
        }
        sample[u + 1] = x;
    }
    double pivot = sample[s / 2];
    int64_t i = lo, j = hi - 1;
    while (i <= j) {
        while (T[3 * i + d] < pivot) i++;
        while (T[3 * j + d] > pivot) j--;
        if (i <= j) {
            kd_swap(T, O, i, j);
            i++; j--;
        }
    }
    /* rows [lo, j] <= pivot, rows [i, hi) >= pivot, rows between equal to it */
    int64_t mid = want < j + 1 ? j + 1 : (want > i ? i : want);
    if (mid <= lo || mid >= hi) {
        kd_select(T, O, lo, hi, want, d);
        *value = T[3 * want + d];
        return want;
    }
    *value = pivot;
    return mid;
}

static void kd_node(double *T, int64_t *O, double *split, int8_t *axis, int64_t *mids,
                    int64_t n_nodes, int64_t node, int64_t lo, int64_t hi, int64_t leaf,
                    int64_t stop_depth, int64_t depth, const double *box_lo,
                    const double *box_hi) {
    /* box_lo, box_hi: a box holding the node's points (its parent's, cut at the split) */
    double mn[3] = {box_lo[0], box_lo[1], box_lo[2]}, mx[3] = {box_hi[0], box_hi[1], box_hi[2]};
    while (hi - lo > leaf && node < n_nodes) {
        if (stop_depth >= 0 && depth >= stop_depth) {
            return;
        }
        int d = 0;
        for (int e = 1; e < 3; e++) {
            if (mx[e] - mn[e] > mx[d] - mn[d]) d = e;
        }
        double value;
        int64_t mid = kd_partition(T, O, lo, hi, d, &value);
        split[node] = value;
        axis[node] = (int8_t)d;
        mids[node] = mid;
        /* the left child here, the right one in a loop turn */
        double left_hi[3] = {mx[0], mx[1], mx[2]};
        left_hi[d] = value;
        kd_node(T, O, split, axis, mids, n_nodes, 2 * node + 1, lo, mid, leaf, stop_depth,
                depth + 1, mn, left_hi);
        mn[d] = value;
        node = 2 * node + 2;
        lo = mid;
        depth++;
    }
}

static PyObject *kd_build(PyObject *self, PyObject *args) {
    PyObject *op, *oo, *os_, *oa, *om;
    Py_ssize_t n, leaf, node, lo, hi, stop_depth, depth;
    if (!PyArg_ParseTuple(args, "OOOOOnnnnnnn", &op, &oo, &os_, &oa, &om, &n, &leaf, &node, &lo,
                          &hi, &stop_depth, &depth)) {
        return NULL;
    }
    if (n < 0 || leaf < 1 || lo < 0 || hi > n || lo > hi || node < 0) {
        PyErr_SetString(PyExc_ValueError, "kd_build: bad sizes");
        return NULL;
    }
    Py_ssize_t n_nodes = PyObject_Length(os_);
    if (n_nodes < 0) {
        return NULL;
    }
    buf_t pa = {0}, oa_ = {0}, sa = {0}, aa = {0}, ma = {0};
    PyObject *result = NULL;
    if (get_contig(op, &pa, 3 * n, 8, 1, "tree") < 0 ||
        get_contig(oo, &oa_, n, 8, 1, "order") < 0 ||
        get_contig(os_, &sa, n_nodes, 8, 1, "split") < 0 ||
        get_contig(oa, &aa, n_nodes, 1, 1, "axis") < 0 ||
        get_contig(om, &ma, n_nodes, 8, 1, "mid") < 0) {
        goto done;
    }
    {
        double *T = pa.view.buf;
        int64_t *O = oa_.view.buf, *M = ma.view.buf;
        double *S = sa.view.buf;
        int8_t *A = aa.view.buf;
        Py_BEGIN_ALLOW_THREADS
        if (hi > lo) {
            double mn[3], mx[3]; /* the box of the points, one pass */
            for (int d = 0; d < 3; d++) {
                mn[d] = mx[d] = T[3 * lo + d];
            }
            for (Py_ssize_t i = lo + 1; i < hi; i++) {
                const double *p = T + 3 * i;
                for (int d = 0; d < 3; d++) {
                    mn[d] = p[d] < mn[d] ? p[d] : mn[d];
                    mx[d] = p[d] > mx[d] ? p[d] : mx[d];
                }
            }
            kd_node(T, O, S, A, M, n_nodes, node, lo, hi, leaf, stop_depth, depth, mn, mx);
        }
        Py_END_ALLOW_THREADS
    }
    result = Py_None;
    Py_INCREF(result);
done:
    release(&pa); release(&oa_); release(&sa); release(&aa); release(&ma);
    return result;
}

typedef struct {
    const double *T; /* points in tree order */
    const double *S;
    const int8_t *A;
    const int64_t *M;
    int64_t n, n_nodes, leaf, k;
    double *best; /* k squared distances, ascending */
    int64_t *who; /* their tree positions */
    int64_t found;
} kd_search_t;

static void kd_offer(kd_search_t *s, double d2, int64_t pos) {
    int64_t k = s->k;
    if (s->found == k && d2 >= s->best[k - 1]) {
        return;
    }
    int64_t t = s->found < k ? s->found : k - 1;
    while (t > 0 && s->best[t - 1] > d2) {
        s->best[t] = s->best[t - 1];
        s->who[t] = s->who[t - 1];
        t--;
    }
    s->best[t] = d2;
    s->who[t] = pos;
    if (s->found < k) s->found++;
}

static void kd_visit(kd_search_t *s, const double *q, int64_t node, int64_t lo, int64_t hi,
                     double *off, double rd) {
    if (hi - lo <= s->leaf || node >= s->n_nodes) {
        for (int64_t i = lo; i < hi; i++) {
            const double *p = s->T + 3 * i;
            double dx = q[0] - p[0], dy = q[1] - p[1], dz = q[2] - p[2];
            double d2 = dx * dx + dy * dy + dz * dz;
            kd_offer(s, d2, i);
        }
        return;
    }
    int d = s->A[node];
    int64_t mid = s->M[node];
    double diff = q[d] - s->S[node];
    int64_t near_c, far_c, nlo, nhi, flo, fhi;
    if (diff < 0) {
        near_c = 2 * node + 1; nlo = lo; nhi = mid;
        far_c = 2 * node + 2; flo = mid; fhi = hi;
    } else {
        near_c = 2 * node + 2; nlo = mid; nhi = hi;
        far_c = 2 * node + 1; flo = lo; fhi = mid;
    }
    kd_visit(s, q, near_c, nlo, nhi, off, rd);
    double old = off[d];
    double rd_far = rd - old * old + diff * diff; /* lower bound of the far side's distances */
    if (s->found < s->k || rd_far <= s->best[s->k - 1]) {
        off[d] = diff;
        kd_visit(s, q, far_c, flo, fhi, off, rd_far);
        off[d] = old;
    }
}

static PyObject *kd_query(PyObject *self, PyObject *args) {
    PyObject *ot, *oo, *os_, *oa, *om, *oq, *od, *oi;
    Py_ssize_t n, leaf, m, k;
    if (!PyArg_ParseTuple(args, "OOOOOnnOnnOO", &ot, &oo, &os_, &oa, &om, &n, &leaf, &oq, &m, &k,
                          &od, &oi)) {
        return NULL;
    }
    if (n < 1 || leaf < 1 || m < 0 || k < 1 || k > n) {
        PyErr_SetString(PyExc_ValueError, "kd_query: bad sizes (1 <= k <= n)");
        return NULL;
    }
    Py_ssize_t n_nodes = PyObject_Length(os_);
    if (n_nodes < 0) {
        return NULL;
    }
    buf_t ta = {0}, oa_ = {0}, sa = {0}, aa = {0}, ma = {0}, qa = {0}, da = {0}, ia = {0};
    PyObject *result = NULL;
    double *best = NULL;
    int64_t *who = NULL;
    if (get_contig(ot, &ta, 3 * n, 8, 0, "tree") < 0 ||
        get_contig(oo, &oa_, n, 8, 0, "order") < 0 ||
        get_contig(os_, &sa, n_nodes, 8, 0, "split") < 0 ||
        get_contig(oa, &aa, n_nodes, 1, 0, "axis") < 0 ||
        get_contig(om, &ma, n_nodes, 8, 0, "mid") < 0 ||
        get_contig(oq, &qa, 3 * m, 8, 0, "queries") < 0 ||
        get_contig(od, &da, m * k, 8, 1, "dist") < 0 ||
        get_contig(oi, &ia, m * k, 8, 1, "index") < 0) {
        goto done;
    }
    best = PyMem_RawMalloc(sizeof(double) * (size_t)k);
    who = PyMem_RawMalloc(sizeof(int64_t) * (size_t)k);
    if (best == NULL || who == NULL) {
        PyErr_NoMemory();
        goto done;
    }
    {
        kd_search_t s = {ta.view.buf, sa.view.buf, aa.view.buf, ma.view.buf, n, n_nodes, leaf, k,
                         best, who, 0};
        const int64_t *O = oa_.view.buf;
        const double *Q = qa.view.buf;
        double *D = da.view.buf;
        int64_t *I = ia.view.buf;
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t j = 0; j < m; j++) {
            double off[3] = {0.0, 0.0, 0.0};
            s.found = 0;
            kd_visit(&s, Q + 3 * j, 0, 0, n, off, 0.0);
            for (Py_ssize_t t = 0; t < k; t++) {
                D[j * k + t] = sqrt(best[t]);
                I[j * k + t] = O[who[t]];
            }
        }
        Py_END_ALLOW_THREADS
    }
    result = Py_None;
    Py_INCREF(result);
done:
    PyMem_RawFree(best);
    PyMem_RawFree(who);
    release(&ta); release(&oa_); release(&sa); release(&aa); release(&ma); release(&qa);
    release(&da); release(&ia);
    return result;
}

static PyMethodDef methods[] = {
    {"unpack", unpack, METH_VARARGS, unpack_doc},
    {"range_cos", range_cos, METH_VARARGS,
     "range_cos(x, y, z, r32, cos_polar): float64 (n,) in; float32 range and float64\n"
     "z / range clipped to [-1, 1] (NaN kept) out."},
    {"assign", assign, METH_VARARGS,
     "assign(x, y, z, valid, cos_a, sin_a, face_map, size, out_face, out_pixel, lo, hi)"},
    {"raster", raster, METH_VARARGS,
     "raster(face, pixel, rbits, start, n_faces, size, key, count, src, nc, dst, f_lo, f_hi)\n"
     "-> number of points whose pixel is outside [0, size * size)"},
    {"finish", finish, METH_VARARGS,
     "finish(key, count, n_faces, size, out_index, out_depth, out_count)"},
    {"gather", gather, METH_VARARGS,
     "gather(face, pixel, range, prob, depth, factor, use_depth, n_faces, face_pixels,\n"
     "       prob_sum, n_direct, n_views) -> number of points with a face or pixel out of range"},
    {"count_keys", count_keys, METH_VARARGS,
     "count_keys(keys, counts): counts[k] += 1 for every int64 key k -> number of keys\n"
     "outside [0, len(counts)) (those are skipped)"},
    {"place", place, METH_VARARGS,
     "place(items, keys, free, end, order, itemsize): order[free[k]++] = item for every item\n"
     "and its int64 key k, in the order given -> number skipped (key out of range, or key k\n"
     "full: free[k] reached end[k] or len(order))"},
    {"copy_columns", copy_columns, METH_VARARGS,
     "copy_columns(dst, d_stride, n, columns): for each of n rows and each column\n"
     "(d_off, src, s_stride, s_off, width, mask), width bytes from src[i * s_stride + s_off]\n"
     "to dst[i * d_stride + d_off] (1-byte items ANDed with mask); at most 16 columns"},
    {"record_stats", record_stats, METH_VARARGS,
     "record_stats(records, n, size, out): int64 out[24] = min/max of the int32 X, Y, Z at\n"
     "bytes 0, 4, 8, counts of byte 14 & 15, min/max of byte 16 (point formats 6-10)"},
    {"kd_build", kd_build, METH_VARARGS,
     "kd_build(tree, order, split, axis, mid, n, leaf, node, lo, hi, stop_depth, depth): the\n"
     "k-d tree's node `node` over rows [lo, hi) of tree (and order) and below it,\n"
     "down to stop_depth (-1: to the leaves), the rows sorted in place"},
    {"kd_query", kd_query, METH_VARARGS,
     "kd_query(tree, order, split, axis, mid, n, leaf, queries, m, k, dist, index): the k\n"
     "nearest points of each query, ascending (float64 distances, int64 point indices)"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "cubeseg.kernels._points",
    "Per-point kernels of the spherical, cubemap and reproject stages (C; see\n"
    "cubeseg/kernels/__init__.py).", -1,
    methods, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__points(void) { return PyModule_Create(&module); }
