/* The streaming innovation kernel compiled: loopwatch.core.innovation_kernel's generated
 * update(), operation for operation, in C.
 *
 * innovation_kernel.py is the reference: it generates Python for a monitor's orders, and this
 * file computes the same sums in the same order on doubles (built with -ffp-contract=off, so
 * that no multiply-add is fused), so that the two give the same numbers bit for bit and the same
 * state (tests/test_innovation_compiled.py holds them to it). Its cells are the generated
 * kernel's, by the same names: a state exported by one restores into the other.
 *
 * Why C: the generated Python's bytecodes per sample are most of a cusum loop's cost, and the
 * issue's speed target is against river's PageHinkley (benchmarks/README.md, "Session 14").
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stddef.h>
#include <string.h>

#ifndef Py_TPFLAGS_HAVE_VECTORCALL
#define Py_TPFLAGS_HAVE_VECTORCALL _Py_TPFLAGS_HAVE_VECTORCALL
#endif

/* what a test reads: z, z less the allowance (mean up), z plus it (mean down); the variance
 * tests' squares: (e / sigma_e)^2 on the noise floor, zz / (1 + ab^2) with the allowance, zz */
enum { READ_Z, READ_ZU, READ_ZD, SQ_EE, SQ_ZV, SQ_ZZ };

typedef struct {
    int mean;   /* a mean test (else a variance test) */
    int up;     /* an increase (sign > 0) */
    double k0;  /* mean: 0.5 design; variance: -0.5 log r */
    double k1;  /* variance: 0.5 (1 - 1/r) */
    int read;   /* one of the enum */
    double inv_h, h;
    double cap; /* the largest increment: half the threshold (no sample alarms alone) */
    int first;  /* the first test of its kind: its ratio starts the kind's statistic */
} Test;

typedef struct {
    PyObject_HEAD
    vectorcallfunc vectorcall;
    /* the monitor, fixed */
    int na, nb, nk, nd, nr, nun, lag, arx_lag, lags, window, change, hold_change, ring;
    int ntests, floor, far_v, far_c, hold_outside;
    long outside; /* the mask's bit of a sample outside the training's range */
    double u0, y0, lam, lam_l1, sigma_w2, alpha, bias, inv_se, vmax, cmax;
    double *a, *b, *d;
    Test *tests;
    /* the cells */
    double *yh, *un, *ph, *g, *er, *cr, *uring;
    int filled, pu, pr;
    double s, h, q, c, hc;
    double *mem;
} Kernel;

static PyTypeObject KernelType;
/* the filling's row, (nan, nan, nan, 0, nan, nan) of math.nan itself, as the generated kernel
 * returns it: rows compare equal by identity, as NaN never does by value */
static PyObject *filling_row;

static double
past_u(const Kernel *k, int j, double u)
{
    if (j == 0)
        return u;
    if (!k->ring)
        return k->un[j - 1];
    /* the ring holds lag j at (pr - j) mod nr: lag nr is the slot pr itself, next written */
    if (j == k->nr)
        return k->uring[k->pr];
    int i = k->pr - j;
    return k->uring[i < 0 ? i + k->nr : i];
}

/* the energy lines of the generated kernel: the change of u_f, the lagged energy, the change
 * sums, the ring index and, once a round, the exact sums */
static void
energy(Kernel *k, double uf)
{
    double xx = 0.0;
    if (k->change || k->hold_change) {
        double x = uf - k->q;
        k->q = uf;
        xx = x * x;
    }
    if (k->lags) {
        double sq = k->change ? xx : uf * uf;
        k->s = k->lam * (k->s + sq) - k->lam_l1 * k->er[k->pu];
        k->h = k->lam * (k->h + sq);
        k->er[k->pu] = sq;
    }
    if (k->hold_change) {
        k->c = k->c + xx - k->cr[k->pu];
        k->hc = k->hc + xx;
        k->cr[k->pu] = xx;
    }
    if (k->window) {
        k->pu += 1;
        if (k->pu == k->window) {
            k->pu = 0;
            if (k->lags) {
                k->s = k->h;
                k->h = 0.0;
            }
            if (k->hold_change) {
                k->c = k->hc;
                k->hc = 0.0;
            }
        }
    }
}

static void
shift(Kernel *k, double u, double y, double eps)
{
    if (k->na) {
        memmove(k->yh + 1, k->yh, (size_t)(k->na - 1) * sizeof(double));
        k->yh[0] = y;
    }
    if (k->nun) {
        memmove(k->un + 1, k->un, (size_t)(k->nun - 1) * sizeof(double));
        k->un[0] = u;
    }
    if (k->nd) {
        memmove(k->ph + 1, k->ph, (size_t)(k->nd - 1) * sizeof(double));
        k->ph[0] = eps;
    }
    if (k->ring) {
        k->uring[k->pr] = u;
        k->pr += 1;
        if (k->pr == k->nr)
            k->pr = 0;
    }
}

/* the kind's statistics of a held sample: each test's ratio, the larger of its kind's */
static void
held(const Kernel *k, double *stat)
{
    for (int i = 0; i < k->ntests; i++) {
        const Test *t = &k->tests[i];
        double r = k->g[i] * t->inv_h;
        double *v = &stat[t->mean];
        if (t->first)
            *v = r;
        else if (r > *v)
            *v = r;
    }
}

/* the generated kernel's refusal: a sample whose sum is not finite */
static int
non_finite(double u, double y)
{
    return (u + y) * 0.0 != 0.0;
}

/* one finite sample: its row into out (e, var, z, mask, variance and mean statistics); returns
 * 0 for a row, 1 while the histories fill (no row) */
static int
compute(Kernel *k, double u, double y, int tested, double *out)
{
    u -= k->u0;
    y -= k->y0;
    double eps = y;
    for (int i = 0; i < k->na; i++)
        eps = eps + k->a[i] * k->yh[i];
    for (int j = 0; j < k->nb; j++)
        eps = eps - k->b[j] * past_u(k, k->nk + j, u);
    double uf = u;
    if (k->filled < k->lag) {
        /* the histories fill; u_f and eps are zero where the record has no history for them */
        if (k->filled >= k->nd) {
            for (int i = 0; i < k->nd; i++)
                uf = uf + k->d[i] * k->un[i];
        }
        else
            uf = 0.0;
        if ((k->change || k->hold_change) && k->filled == k->nd)
            k->q = uf;
        if (k->filled < k->arx_lag)
            eps = 0.0;
        energy(k, uf);
        k->filled += 1;
        shift(k, u, y, eps);
        return 1;
    }
    for (int i = 0; i < k->nd; i++)
        uf = uf + k->d[i] * k->un[i];
    double e = eps;
    for (int i = 0; i < k->nd; i++)
        e = e + k->d[i] * k->ph[i];
    double var = k->lags ? k->sigma_w2 + k->alpha * k->s : k->sigma_w2;
    energy(k, uf);
    shift(k, u, y, eps);
    double sd = sqrt(var);
    double z = e / sd;
    double zz = z * z;
    double reads[6];
    reads[READ_Z] = z;
    reads[SQ_ZZ] = zz;
    if (k->floor) {
        double ee = e * k->inv_se;
        reads[SQ_EE] = ee * ee;
    }
    if (k->bias != 0.0) {
        double ab = k->bias * (uf > 0.0 ? uf : -uf) / sd;
        reads[READ_ZU] = z - ab;
        reads[READ_ZD] = z + ab;
        reads[SQ_ZV] = zz / (1.0 + ab * ab);
    }
    long alarm = 0;
    /* the larger ratio of each kind's tests: [0] variance, [1] mean */
    double stat[2] = {0.0, 0.0};
    int far = (k->far_v && var > k->vmax) || (k->far_c && k->c > k->cmax);
    if (tested && far)
        alarm = k->outside;
    if (tested && !(far && k->hold_outside)) {
        for (int i = 0; i < k->ntests; i++) {
            const Test *t = &k->tests[i];
            double *g = &k->g[i];
            double *v = &stat[t->mean];
            if (t->mean && !t->up) {
                double x = reads[t->read] + t->k0;
                *g -= x > -t->cap ? x : -t->cap;
            }
            else {
                double x = t->mean ? reads[t->read] - t->k0 : t->k0 + t->k1 * reads[t->read];
                *g += x < t->cap ? x : t->cap;
            }
            if (*g < 0.0) {
                *g = 0.0;
                if (t->first)
                    *v = 0.0;
            }
            else {
                double r = *g * t->inv_h;
                if (t->first || r > *v)
                    *v = r;
                if (*g > t->h) {
                    *g = 0.0;
                    alarm |= 1L << i;
                }
            }
        }
    }
    else
        held(k, stat);
    out[0] = e, out[1] = var, out[2] = z, out[3] = (double)alarm, out[4] = stat[0];
    out[5] = stat[1];
    return 0;
}

static PyObject *
step(Kernel *k, PyObject *uo, PyObject *yo, int tested)
{
    double u = PyFloat_CheckExact(uo) ? PyFloat_AS_DOUBLE(uo) : PyFloat_AsDouble(uo);
    if (u == -1.0 && PyErr_Occurred())
        return NULL;
    double y = PyFloat_CheckExact(yo) ? PyFloat_AS_DOUBLE(yo) : PyFloat_AsDouble(yo);
    if (y == -1.0 && PyErr_Occurred())
        return NULL;
    if (non_finite(u, y))
        return PyErr_Format(PyExc_ValueError, "non-finite sample u=%R, y=%R", uo, yo);
    double row[6];
    if (compute(k, u, y, tested, row)) {
        Py_INCREF(filling_row);
        return filling_row;
    }
    PyObject *out = PyTuple_New(6);
    if (out == NULL)
        return NULL;
    PyObject *items[6] = {PyFloat_FromDouble(row[0]), PyFloat_FromDouble(row[1]),
                          PyFloat_FromDouble(row[2]),   PyLong_FromLong((long)row[3]),
                          PyFloat_FromDouble(row[4]),   PyFloat_FromDouble(row[5])};
    for (int i = 0; i < 6; i++) {
        if (items[i] == NULL) {
            for (int j = 0; j < 6; j++)
                Py_XDECREF(items[j]);
            Py_DECREF(out);
            return NULL;
        }
    }
    for (int i = 0; i < 6; i++)
        PyTuple_SET_ITEM(out, i, items[i]);
    return out;
}

static PyObject *
kernel_vectorcall(PyObject *self, PyObject *const *args, size_t nargsf, PyObject *kwnames)
{
    Py_ssize_t n = PyVectorcall_NARGS(nargsf);
    PyObject *tested = Py_True;
    Py_ssize_t nkw = kwnames == NULL ? 0 : PyTuple_GET_SIZE(kwnames);
    if (n < 2 || n + nkw > 3) {
        PyErr_Format(PyExc_TypeError, "update(u, y, tested=True) takes 2 or 3 arguments (%zd given)",
                     n + nkw);
        return NULL;
    }
    if (n == 3)
        tested = args[2];
    else if (nkw == 1) {
        PyObject *name = PyTuple_GET_ITEM(kwnames, 0);
        if (!PyUnicode_Check(name) || PyUnicode_CompareWithASCIIString(name, "tested") != 0) {
            PyErr_Format(PyExc_TypeError, "update() got an unexpected keyword argument %R", name);
            return NULL;
        }
        tested = args[2];
    }
    int t = tested == Py_True ? 1 : tested == Py_False ? 0 : PyObject_IsTrue(tested);
    if (t < 0)
        return NULL;
    return step((Kernel *)self, args[0], args[1], t);
}

/* ---- construction, state ---- */

static int
doubles(PyObject *seq, const char *what, double *out, Py_ssize_t n)
{
    PyObject *fast = PySequence_Fast(seq, what);
    if (fast == NULL)
        return -1;
    if (PySequence_Fast_GET_SIZE(fast) != n) {
        PyErr_Format(PyExc_ValueError, "%s has %zd values, not %zd", what,
                     PySequence_Fast_GET_SIZE(fast), n);
        Py_DECREF(fast);
        return -1;
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        out[i] = PyFloat_AsDouble(PySequence_Fast_GET_ITEM(fast, i));
        if (out[i] == -1.0 && PyErr_Occurred()) {
            Py_DECREF(fast);
            return -1;
        }
    }
    Py_DECREF(fast);
    return 0;
}

static int
cell_double(PyObject *state, const char *name, double *out)
{
    PyObject *v = PyMapping_GetItemString(state, name);
    if (v == NULL)
        return -1;
    *out = PyFloat_AsDouble(v);
    Py_DECREF(v);
    return (*out == -1.0 && PyErr_Occurred()) ? -1 : 0;
}

static int
cell_int(PyObject *state, const char *name, int *out)
{
    PyObject *v = PyMapping_GetItemString(state, name);
    if (v == NULL)
        return -1;
    long x = PyLong_AsLong(v);
    Py_DECREF(v);
    if (x == -1 && PyErr_Occurred())
        return -1;
    *out = (int)x;
    return 0;
}

static int
cell_list(PyObject *state, const char *name, double *out, Py_ssize_t n)
{
    PyObject *v = PyMapping_GetItemString(state, name);
    if (v == NULL)
        return -1;
    int rc = doubles(v, name, out, n);
    Py_DECREF(v);
    return rc;
}

static int
named(PyObject *state, const char *prefix, int first, double *out, int n)
{
    char key[32];
    for (int i = 0; i < n; i++) {
        snprintf(key, sizeof key, "%s%d", prefix, i + first);
        if (cell_double(state, key, &out[i]) < 0)
            return -1;
    }
    return 0;
}

static int
restore(Kernel *k, PyObject *state)
{
    if (named(state, "y_", 1, k->yh, k->na) < 0 || named(state, "u_", 1, k->un, k->nun) < 0 ||
        named(state, "p_", 1, k->ph, k->nd) < 0 || named(state, "g_", 0, k->g, k->ntests) < 0 ||
        cell_int(state, "filled", &k->filled) < 0)
        return -1;
    if (k->window && cell_int(state, "pu", &k->pu) < 0)
        return -1;
    if (k->lags && (cell_double(state, "s", &k->s) < 0 || cell_double(state, "h", &k->h) < 0 ||
                    cell_list(state, "er", k->er, k->lags) < 0))
        return -1;
    if ((k->change || k->hold_change) && cell_double(state, "q", &k->q) < 0)
        return -1;
    if (k->hold_change && (cell_double(state, "c", &k->c) < 0 || cell_double(state, "hc", &k->hc) < 0 ||
                           cell_list(state, "cr", k->cr, k->window) < 0))
        return -1;
    if (k->ring && (cell_int(state, "pr", &k->pr) < 0 || cell_list(state, "uring", k->uring, k->nr) < 0))
        return -1;
    if (k->filled < 0 || (k->window && (k->pu < 0 || k->pu >= k->window)) ||
        (k->ring && (k->pr < 0 || k->pr >= k->nr))) {
        PyErr_SetString(PyExc_ValueError, "kernel state: filled, pu or pr out of range");
        return -1;
    }
    return 0;
}

static void
kernel_dealloc(Kernel *k)
{
    PyMem_Free(k->mem);
    Py_TYPE(k)->tp_free((PyObject *)k);
}

static PyObject *
kernel_new(PyTypeObject *type, PyObject *args, PyObject *kwds)
{
    static char *names[] = {"a", "b", "nk", "d", "u0", "y0", "lag", "arx_lag", "lags", "window",
                            "change", "hold_change", "ring", "named_inputs", "lam", "lam_l1",
                            "sigma_w2", "alpha", "tests", "bias", "floor", "inv_se", "vmax",
                            "cmax", "hold_outside", "outside", "state", NULL};
    PyObject *a, *b, *d, *tests, *state = Py_None;
    int nk, lag, arx_lag, lags, window, change, hold_change, ring, nun, floor, hold_outside;
    long outside;
    double u0, y0, lam, lam_l1, sigma_w2, alpha, bias, inv_se, vmax, cmax;
    if (!PyArg_ParseTupleAndKeywords(
            args, kwds, "OOiOddiiiipppiddddOdpdddpl|O", names, &a, &b, &nk, &d, &u0, &y0, &lag,
            &arx_lag, &lags, &window, &change, &hold_change, &ring, &nun, &lam, &lam_l1,
            &sigma_w2, &alpha, &tests, &bias, &floor, &inv_se, &vmax, &cmax, &hold_outside,
            &outside, &state))
        return NULL;
    Py_ssize_t na = PySequence_Length(a), nb = PySequence_Length(b), nd = PySequence_Length(d);
    Py_ssize_t nt = PySequence_Length(tests);
    if (na < 0 || nb < 0 || nd < 0 || nt < 0)
        return NULL;
    int nr = nk + (int)nb - 1;
    if (nk < 0 || nun < 0 || lags < 0 || window < 0 || nt > 30 || (ring && nr < 1) ||
        (lags && window != lags) || (hold_change && window < 1)) {
        PyErr_SetString(PyExc_ValueError, "an inconsistent kernel layout");
        return NULL;
    }
    if (!ring && nr > nun) {
        PyErr_SetString(PyExc_ValueError, "named_inputs is shorter than the dead time needs");
        return NULL;
    }
    Kernel *k = (Kernel *)type->tp_alloc(type, 0);
    if (k == NULL)
        return NULL;
    k->vectorcall = kernel_vectorcall;
    k->na = (int)na, k->nb = (int)nb, k->nk = nk, k->nd = (int)nd, k->nr = nr, k->nun = nun;
    k->lag = lag, k->arx_lag = arx_lag, k->lags = lags, k->window = window, k->change = change;
    k->hold_change = hold_change, k->ring = ring, k->ntests = (int)nt, k->floor = floor;
    k->u0 = u0, k->y0 = y0, k->lam = lam, k->lam_l1 = lam_l1, k->sigma_w2 = sigma_w2;
    k->alpha = alpha, k->bias = bias, k->inv_se = inv_se, k->vmax = vmax, k->cmax = cmax;
    k->far_v = isfinite(vmax), k->far_c = hold_change && isfinite(cmax);
    k->hold_outside = hold_outside, k->outside = outside;
    /* one block: coefficients, then the cells, then the tests */
    Py_ssize_t nmem = na + nb + nd + na + nun + nd + nt + lags + window + (ring ? nr : 0);
    size_t bytes = (size_t)nmem * sizeof(double) + (size_t)nt * sizeof(Test) + 1;
    k->mem = PyMem_Calloc(1, bytes);
    if (k->mem == NULL) {
        Py_DECREF(k);
        return PyErr_NoMemory();
    }
    double *p = k->mem;
    k->a = p, p += na;
    k->b = p, p += nb;
    k->d = p, p += nd;
    k->yh = p, p += na;
    k->un = p, p += nun;
    k->ph = p, p += nd;
    k->g = p, p += nt;
    k->er = p, p += lags;
    k->cr = p, p += window;
    k->uring = p, p += ring ? nr : 0;
    k->tests = (Test *)p;
    if (doubles(a, "a", k->a, na) < 0 || doubles(b, "b", k->b, nb) < 0 ||
        doubles(d, "d", k->d, nd) < 0)
        goto fail;
    int seen[2] = {0, 0};
    for (Py_ssize_t i = 0; i < nt; i++) {
        Test *t = &k->tests[i];
        PyObject *item = PySequence_GetItem(tests, i);
        if (item == NULL)
            goto fail;
        int ok = PyArg_ParseTuple(item, "ppddiddd", &t->mean, &t->up, &t->k0, &t->k1, &t->read,
                                  &t->inv_h, &t->h, &t->cap);
        Py_DECREF(item);
        if (!ok)
            goto fail;
        if (t->read < READ_Z || t->read > SQ_ZZ) {
            PyErr_SetString(PyExc_ValueError, "a test reads an unknown quantity");
            goto fail;
        }
        t->first = !seen[t->mean];
        seen[t->mean] = 1;
    }
    if (state != Py_None && restore(k, state) < 0)
        goto fail;
    return (PyObject *)k;
fail:
    Py_DECREF(k);
    return NULL;
}

static int
put(PyObject *dict, const char *name, PyObject *v)
{
    if (v == NULL)
        return -1;
    int rc = PyDict_SetItemString(dict, name, v);
    Py_DECREF(v);
    return rc;
}

static PyObject *
list_of(const double *x, int n)
{
    PyObject *out = PyList_New(n);
    for (int i = 0; out != NULL && i < n; i++) {
        PyObject *v = PyFloat_FromDouble(x[i]);
        if (v == NULL) {
            Py_CLEAR(out);
            break;
        }
        PyList_SET_ITEM(out, i, v);
    }
    return out;
}

static int
put_named(PyObject *dict, const char *prefix, int first, const double *x, int n)
{
    char key[32];
    for (int i = 0; i < n; i++) {
        snprintf(key, sizeof key, "%s%d", prefix, i + first);
        if (put(dict, key, PyFloat_FromDouble(x[i])) < 0)
            return -1;
    }
    return 0;
}

static PyObject *
kernel_export(Kernel *k, PyObject *Py_UNUSED(ignored))
{
    PyObject *st = PyDict_New();
    if (st == NULL)
        return NULL;
    if (put_named(st, "y_", 1, k->yh, k->na) < 0 || put_named(st, "u_", 1, k->un, k->nun) < 0 ||
        put_named(st, "p_", 1, k->ph, k->nd) < 0 || put_named(st, "g_", 0, k->g, k->ntests) < 0 ||
        put(st, "filled", PyLong_FromLong(k->filled)) < 0)
        goto fail;
    if (k->window && put(st, "pu", PyLong_FromLong(k->pu)) < 0)
        goto fail;
    if (k->lags && (put(st, "s", PyFloat_FromDouble(k->s)) < 0 ||
                    put(st, "h", PyFloat_FromDouble(k->h)) < 0 ||
                    put(st, "er", list_of(k->er, k->lags)) < 0))
        goto fail;
    if ((k->change || k->hold_change) && put(st, "q", PyFloat_FromDouble(k->q)) < 0)
        goto fail;
    if (k->hold_change && (put(st, "c", PyFloat_FromDouble(k->c)) < 0 ||
                           put(st, "hc", PyFloat_FromDouble(k->hc)) < 0 ||
                           put(st, "cr", list_of(k->cr, k->window)) < 0))
        goto fail;
    if (k->ring && (put(st, "pr", PyLong_FromLong(k->pr)) < 0 ||
                    put(st, "uring", list_of(k->uring, k->nr)) < 0))
        goto fail;
    return st;
fail:
    Py_DECREF(st);
    return NULL;
}

/* run(u, y, tested, out): the kernel over a batch, each sample as update() takes it; u and y
 * contiguous doubles, tested contiguous bools, out writable doubles of 6 rows of len(u) (the
 * filling's rows NaN, its mask 0). A non-finite sample refuses the batch before any is taken. */
static PyObject *
kernel_run(Kernel *k, PyObject *args)
{
    Py_buffer ub, yb, tb, ob;
    if (!PyArg_ParseTuple(args, "y*y*y*w*", &ub, &yb, &tb, &ob))
        return NULL;
    PyObject *result = NULL;
    Py_ssize_t n = ub.len / (Py_ssize_t)sizeof(double);
    if (ub.len != n * (Py_ssize_t)sizeof(double) || yb.len != ub.len || tb.len != n ||
        ob.len != 6 * ub.len) {
        PyErr_SetString(PyExc_ValueError,
                        "run(u, y, tested, out): u and y of n doubles, tested of n bools, out of "
                        "6 n doubles");
        goto done;
    }
    const double *u = ub.buf, *y = yb.buf;
    const unsigned char *tested = tb.buf;
    double *out = ob.buf;
    for (Py_ssize_t i = 0; i < n; i++) {
        if (non_finite(u[i], y[i])) {
            PyObject *uo = PyFloat_FromDouble(u[i]), *yo = PyFloat_FromDouble(y[i]);
            if (uo != NULL && yo != NULL)
                PyErr_Format(PyExc_ValueError, "non-finite sample u=%R, y=%R", uo, yo);
            Py_XDECREF(uo);
            Py_XDECREF(yo);
            goto done;
        }
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        double row[6];
        if (compute(k, u[i], y[i], tested[i] != 0, row)) {
            row[0] = row[1] = row[2] = row[4] = row[5] = Py_NAN;
            row[3] = 0.0;
        }
        for (int j = 0; j < 6; j++)
            out[j * n + i] = row[j];
    }
    result = Py_NewRef(Py_None);
done:
    PyBuffer_Release(&ub);
    PyBuffer_Release(&yb);
    PyBuffer_Release(&tb);
    PyBuffer_Release(&ob);
    return result;
}

static PyMethodDef kernel_methods[] = {
    {"run", (PyCFunction)kernel_run, METH_VARARGS,
     "run(u, y, tested, out): the kernel over a batch, its rows into out (6 x n doubles)."},
    {"export", (PyCFunction)kernel_export, METH_NOARGS,
     "The kernel's cells by name, as innovation_kernel.export gives a generated kernel's."},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject KernelType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "loopwatch.core._innovation.Kernel",
    .tp_basicsize = sizeof(Kernel),
    .tp_dealloc = (destructor)kernel_dealloc,
    .tp_vectorcall_offset = offsetof(Kernel, vectorcall),
    .tp_call = PyVectorcall_Call,
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_HAVE_VECTORCALL,
    .tp_doc = "update(u, y, tested=True): innovation_kernel's update() compiled.",
    .tp_methods = kernel_methods,
    .tp_new = kernel_new,
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_innovation",
    "The streaming innovation kernel compiled (loopwatch.core.innovation_kernel).", -1, NULL,
};

PyMODINIT_FUNC
PyInit__innovation(void)
{
    if (PyType_Ready(&KernelType) < 0)
        return NULL;
    if (filling_row == NULL) {
        PyObject *math = PyImport_ImportModule("math");
        PyObject *nan = math == NULL ? NULL : PyObject_GetAttrString(math, "nan");
        PyObject *zero = PyLong_FromLong(0);
        Py_XDECREF(math);
        if (nan == NULL || zero == NULL) {
            Py_XDECREF(nan);
            Py_XDECREF(zero);
            return NULL;
        }
        filling_row = PyTuple_Pack(6, nan, nan, nan, zero, nan, nan);
        Py_DECREF(nan);
        Py_DECREF(zero);
        if (filling_row == NULL)
            return NULL;
    }
    PyObject *m = PyModule_Create(&module);
    if (m == NULL)
        return NULL;
    Py_INCREF(&KernelType);
    if (PyModule_AddObject(m, "Kernel", (PyObject *)&KernelType) < 0) {
        Py_DECREF(&KernelType);
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
