/*
 * softpcc controller -- feedforward + PD law with pressure allocation, sampled.
 *
 * The law is the CasADi function softpcc.control.control_function, generated
 * into controller_casadi.c (CTRL_LAW in config.h):
 *   (q, qd, q_d, qd_d, u_ff, kp, kv, p) -> (u, tau)
 *   tau = M(q) [kv (qd_d - qd) + kp (q_d - q)] + H(q) u_ff,  u = limit(H^+ tau)
 * The reference (q_d, qd_d, u_ff on the control grid, u_ff already previewed
 * and lag-compensated) is a time table read at instantiation from
 * resources/reference.csv: one row per grid point, columns
 *   t, q_d[1..N_Q], qd_d[1..N_Q], u_ff[1..N_U]
 * (comma separated; lines starting with '#' and a header line are skipped);
 * between rows the table is held (zero-order hold), past the end the last
 * row is held.
 *
 * Sampling: time events at t_k = t0 + k / sample_rate.  At t_k the law is
 * evaluated with the reference row of t_k and the inputs q, qd at t_k; the
 * outputs are held until t_{k+1}.  "The inputs at t_k" are the latest ones
 * set while the time is t_k: an importer that sets q, qd at a communication
 * point t_k (or in event mode at t_k) and then reads p_cmd gets the command
 * of these inputs (direct feedthrough at sample instants only:
 * dependenciesKind="discrete").  A co-simulation step that ends at t_k
 * evaluates the sample with the inputs of the step start; it is evaluated
 * again if new inputs are set at t_k before the next doStep.
 *
 * With the estimator (CTRL_ESTIMATOR, softpcc.export.controller_fmu's option
 * estimator=True) the generated function is softpcc.loop.master's
 * loop_step_function instead: the Kalman filter of
 * softpcc.loop.estimation.filter_function, then the same law,
 *   (x, markers, visible, rpy, new_cam, new_imu, r, Q, dt, q_true, qd_true,
 *    use_true, ref, kp, kv, p) -> (x_next, u, q_hat)
 * with the filter state x kept here between samples.  The sensors' sample
 * instants (IMU j / imu_rate, camera j / camera_rate + camera_latency) give
 * the flags new_imu, new_cam of a sample as in the master: a measurement is
 * new at the first sample at or after it arrives (and at the first sample).
 *
 * The resources folder is found from the location of this shared library
 * (<fmu>/binaries/<platform>/<id>.so -> <fmu>/resources), so no FMI-layer
 * support for the resource location is needed.
 */
#if !defined(_WIN32) && !defined(_GNU_SOURCE)
#define _GNU_SOURCE     /* dladdr */
#endif
#include <ctype.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#ifdef _WIN32
#include <windows.h>
#else
#include <dlfcn.h>
#endif

#include "model.h"
#include "controller_casadi.h"

#define CAT_(a, b) a##b
#define CAT(a, b) CAT_(a, b)

#define NCOL (1 + 2 * N_Q + N_U)
/* the law's Jacobian (by CTRL_JAC, softpcc.export.controller_fmu._law_jacobian, its
 * product with a seed): rows u[, q_hat], columns the inputs [markers, visible, rpy,] q, qd */
#ifdef CTRL_ESTIMATOR
#define N_SENSOR_IN (VR_RPY + 3 - VR_MARKERS)
#define CTRL_JAC_ROWS (N_U + N_Q)
#else
#define N_SENSOR_IN 0
#define CTRL_JAC_ROWS N_U
#endif
#define CTRL_JAC_COLS (N_SENSOR_IN + 2 * N_Q)
#define PATH_MAX_LEN 4096

typedef struct {
    double *tab;                /* rows x NCOL, row-major */
    long rows;
    int64_t k;                  /* index of the next sample (64 bits also where long has 32) */
    const double *arg[CTRL_SZ_ARG];
    double *res[CTRL_SZ_RES];
    casadi_int iw[CTRL_SZ_IW > 0 ? CTRL_SZ_IW : 1];
    double w[CTRL_SZ_W > 0 ? CTRL_SZ_W : 1];
    double jac[CTRL_JAC_ROWS * CTRL_JAC_COLS];  /* d(u[, q_hat]) / d inputs, column-major */
#ifdef CTRL_ESTIMATOR
    double xin[N_XF];           /* filter state entering sample kx */
    double xout[N_XF];          /* ... and leaving it */
    long kx;                    /* the sample xin/xout belong to (-1: none yet) */
    double flags[3];            /* new_cam, new_imu, dt of sample kx */
#endif
} CtrlData;

#define CD ((CtrlData *)comp->data)
#define V(vr) (comp->v[vr])

/* an object inside this library: its address names the library (a data
 * pointer, since ISO C has no conversion of function pointers to void *) */
static const char libraryAnchor = 0;

/* <fmu>/resources/<file> from the path of this library */
static int resourceFile(char *buf, size_t n, const char *file) {
#ifdef _WIN32
    HMODULE h = NULL;
    if (!GetModuleHandleExA(GET_MODULE_HANDLE_EX_FLAG_FROM_ADDRESS |
                            GET_MODULE_HANDLE_EX_FLAG_UNCHANGED_REFCOUNT,
                            (LPCSTR)&libraryAnchor, &h)) return -1;
    DWORD len = GetModuleFileNameA(h, buf, (DWORD)n);
    if (len == 0 || len >= n) return -1;
#else
    Dl_info info;
    if (!dladdr((const void *)&libraryAnchor, &info) || !info.dli_fname) return -1;
    if (strlen(info.dli_fname) >= n) return -1;
    strcpy(buf, info.dli_fname);
#endif
    for (int i = 0; i < 3; i++) {               /* <id>.so, <platform>, binaries */
        char *s = strrchr(buf, '/');
#ifdef _WIN32
        char *b = strrchr(buf, '\\');
        if (!s || (b && b > s)) s = b;
#endif
        if (!s) return -1;
        *s = '\0';
    }
    if (strlen(buf) + strlen("/resources/") + strlen(file) + 1 > n) return -1;
    strcat(buf, "/resources/");
    strcat(buf, file);
    return 0;
}

static Status loadTable(ModelInstance *comp) {
    char path[PATH_MAX_LEN];
    if (resourceFile(path, sizeof(path), "reference.csv") != 0) {
        logError(comp, "controller: cannot locate the FMU's resources folder.");
        return ST_ERR;
    }
    FILE *f = fopen(path, "r");
    if (!f) {
        logError(comp, "controller: cannot open the reference table %s.", path);
        return ST_ERR;
    }
    size_t cap = 1024;
    double *tab = (double *)malloc(cap * NCOL * sizeof(double));
    long rows = 0;
    char line[65536];
    long lineNo = 0;
    Status st = ST_OK;
    while (tab && fgets(line, sizeof(line), f)) {
        lineNo++;
        char *c = line;
        while (*c == ' ' || *c == '\t') c++;
        if (*c == '#' || *c == '\n' || *c == '\r' || *c == '\0' || isalpha((unsigned char)*c))
            continue;                            /* comment, blank or header line */
        if ((size_t)rows == cap) {
            cap *= 2;
            double *t2 = (double *)realloc(tab, cap * NCOL * sizeof(double));
            if (!t2) { free(tab); tab = NULL; break; }
            tab = t2;
        }
        double *row = tab + rows * NCOL;
        for (int j = 0; j < NCOL; j++) {
            char *end;
            row[j] = strtod(c, &end);
            if (end == c || !isfinite(row[j])) {
                logError(comp, "controller: %s line %ld: column %d is not a finite number "
                         "(expected %d columns: t, q_d, qd_d, u_ff).", path, lineNo, j + 1, NCOL);
                st = ST_ERR;
                break;
            }
            c = end;
            while (*c == ' ' || *c == '\t') c++;
            if (j < NCOL - 1) {
                if (*c != ',') {
                    logError(comp, "controller: %s line %ld has %d columns, expected %d.",
                             path, lineNo, j + 1, NCOL);
                    st = ST_ERR;
                    break;
                }
                c++;
            }
        }
        if (st != ST_OK) break;
        if (rows > 0 && !(row[0] > row[-NCOL])) {
            logError(comp, "controller: %s line %ld: times must increase.", path, lineNo);
            st = ST_ERR;
            break;
        }
        rows++;
    }
    fclose(f);
    if (!tab) { logError(comp, "controller: out of memory (reference table)."); return ST_ERR; }
    if (st == ST_OK && rows == 0) {
        logError(comp, "controller: the reference table %s has no rows.", path);
        st = ST_ERR;
    }
    if (st != ST_OK) { free(tab); return st; }
    CD->tab = tab;
    CD->rows = rows;
    return ST_OK;
}

Status model_instantiate(ModelInstance *comp) {
    comp->data = calloc(1, sizeof(CtrlData));
    if (!comp->data) { logError(comp, "controller: out of memory"); return ST_ERR; }
    CAT(CTRL_LAW, _incref)();
    return loadTable(comp);
}

void model_free(ModelInstance *comp) {
    if (!comp->data) return;
    CAT(CTRL_LAW, _decref)();
    free(CD->tab);
    free(comp->data);
    comp->data = NULL;
}

/* sample instants by index, never by accumulation */
static double sampleTime(ModelInstance *comp, int64_t k) {
    return comp->startTime + (double)k / V(VR_RATE);
}

Status model_checkStep(ModelInstance *comp, double h) {
    if (checkTimeResolution(comp, "controller", V(VR_RATE), TIME + h) != ST_OK) return ST_ERR;
    return checkEventCount(comp, "controller", h * V(VR_RATE));
}

/* the last row with time <= t (the first row before the table) */
static const double *rowAt(ModelInstance *comp, double t) {
    const CtrlData *d = CD;
    long lo = 0, hi = d->rows - 1;
    if (t < d->tab[0] + EVENT_EPS) return d->tab;
    while (lo < hi) {
        long mid = (lo + hi + 1) / 2;
        if (d->tab[mid * NCOL] <= t + EVENT_EPS) lo = mid; else hi = mid - 1;
    }
    return d->tab + lo * NCOL;
}

static void lawArgs(ModelInstance *comp, const double *row);

#ifdef CTRL_ESTIMATOR
/* how many of the events j / rate + latency (j >= 0) have arrived by t */
static double arrived(double t, double rate, double latency) {
    const double x = t + 1e-9 - latency;     /* the master's tolerance */
    return x < 0 ? 0 : floor(x * rate) + 1;
}

/* the filter (from its state before sample k) and the law at sample k */
static Status estimateAndControl(ModelInstance *comp, long k, const double *row) {
    CtrlData *d = CD;
    if (k != d->kx) {                        /* a new sample: the last one's state is final */
        if (d->kx >= 0) memcpy(d->xin, d->xout, sizeof(d->xin));
        d->kx = k;
    }
    const double t = sampleTime(comp, k), tp = sampleTime(comp, k - 1);
    const double cr = V(VR_CAM_RATE), cl = V(VR_CAM_LATENCY), ir = V(VR_IMU_RATE);
    d->flags[0] = k == 0 || arrived(t, cr, cl) > arrived(tp, cr, cl);
    d->flags[1] = k == 0 || arrived(t, ir, 0.0) > arrived(tp, ir, 0.0);
    d->flags[2] = k == 0 ? 0.0 : 1.0 / V(VR_RATE);   /* no prediction before the first */
    lawArgs(comp, row);
    d->res[0] = d->xout;
    d->res[1] = &comp->v[VR_U];
    d->res[2] = &comp->v[VR_QHAT];
    if (CTRL_LAW(d->arg, d->res, d->iw, d->w, 0)) {
        logError(comp, "controller: evaluation of the estimator and law failed at t = %g.", TIME);
        return ST_ERR;
    }
    return ST_OK;
}
#endif

/* the law's arguments at the current inputs and sample (d->flags, d->xin of the
 * sample being evaluated), shared by the law and its Jacobian */
static void lawArgs(ModelInstance *comp, const double *row) {
    CtrlData *d = CD;
#ifdef CTRL_ESTIMATOR
    const double *args[16] = {d->xin, &comp->v[VR_MARKERS], &comp->v[VR_VISIBLE],
                              &comp->v[VR_RPY], &d->flags[0], &d->flags[1], &comp->v[VR_R],
                              &comp->v[VR_QN], &d->flags[2], &comp->v[VR_Q], &comp->v[VR_QD],
                              &comp->v[VR_USE_TRUE], row + 1, &comp->v[VR_KP],
                              &comp->v[VR_KV], &comp->v[VR_P0]};
    for (int i = 0; i < 16; i++) d->arg[i] = args[i];
#else
    d->arg[0] = &comp->v[VR_Q];
    d->arg[1] = &comp->v[VR_QD];
    d->arg[2] = row + 1;
    d->arg[3] = row + 1 + N_Q;
    d->arg[4] = row + 1 + 2 * N_Q;
    d->arg[5] = &comp->v[VR_KP];
    d->arg[6] = &comp->v[VR_KV];
    d->arg[7] = &comp->v[VR_P0];
#endif
}

/* the command of sample k from the current inputs */
static Status evaluate(ModelInstance *comp, int64_t k) {
    CtrlData *d = CD;
    const double *row = rowAt(comp, sampleTime(comp, k));
#ifdef CTRL_ESTIMATOR
    Status st = estimateAndControl(comp, k, row);
    if (st != ST_OK) return st;
#else
    lawArgs(comp, row);
    d->res[0] = &comp->v[VR_U];
    d->res[1] = &comp->v[VR_TAU];
    if (CTRL_LAW(d->arg, d->res, d->iw, d->w, 0)) {
        logError(comp, "controller: evaluation of the control law failed at t = %g.", TIME);
        return ST_ERR;
    }
#endif
    for (int i = 0; i < N_U; i++) {
        if (!isfinite(V(VR_U + i))) {
            logError(comp, "controller: command %s is not finite at t = %g.", VARS[VR_U + i].name,
                     TIME);
            return ST_ERR;
        }
    }
    for (int i = 0; i < N_Q; i++) V(VR_QREF + i) = row[1 + i];
    for (int i = 0; i < N_U; i++) V(VR_UFF + i) = row[1 + 2 * N_Q + i];
    return ST_OK;
}

Status model_initialize(ModelInstance *comp) {
    if (!(V(VR_RATE) > 0)) {
        logError(comp, "controller: sample_rate must be positive.");
        return ST_ERR;
    }
    if (checkTimeResolution(comp, "controller", V(VR_RATE), comp->startTime) != ST_OK)
        return ST_ERR;
    CD->k = 0;
#ifdef CTRL_ESTIMATOR
    memcpy(CD->xin, &comp->v[VR_XF0], sizeof(CD->xin));   /* the filter's initial state */
    CD->kx = -1;
#endif
    Status s = evaluate(comp, 0);                /* the sample at t0 */
    if (s != ST_OK) return s;
    CD->k = 1;
    comp->nextEventTimeDefined = true;
    comp->nextEventTime = sampleTime(comp, 1);
    return ST_OK;
}

Status model_calculateValues(ModelInstance *comp) {
    /* at a sample instant the command follows the latest inputs */
    if (CD->k > 0 && fabs(TIME - sampleTime(comp, CD->k - 1)) <= EVENT_EPS)
        return evaluate(comp, CD->k - 1);
    return ST_OK;
}

Status model_eventUpdate(ModelInstance *comp) {
    /* model exchange may jump the time arbitrarily far: bound the catch-up */
    if (checkTimeResolution(comp, "controller", V(VR_RATE), TIME) != ST_OK) return ST_ERR;
    if (checkEventCount(comp, "controller", (TIME - sampleTime(comp, CD->k)) * V(VR_RATE))
        != ST_OK) return ST_ERR;
    while (sampleTime(comp, CD->k) <= TIME + EVENT_EPS) {
        Status s = evaluate(comp, CD->k);
        if (s != ST_OK) return s;
        CD->k++;
    }
    comp->nextEventTimeDefined = true;
    comp->nextEventTime = sampleTime(comp, CD->k);
    return ST_OK;
}

Status model_advance(ModelInstance *comp, double h) { (void)comp; (void)h; return ST_OK; }

Status model_prepareGet(ModelInstance *comp, const unsigned vr[], size_t nvr) {
    (void)comp; (void)vr; (void)nvr;    /* every variable is computed eagerly */
    return ST_OK;
}

/* FMU state: the sample index and, with the estimator, the filter's state
 * around its last sample (the reference table is loaded at instantiation) */
void model_saveState(ModelInstance *comp, StateWriter *w) {
    const CtrlData *d = CD;
    putBytes(w, &d->k, sizeof(d->k));
#ifdef CTRL_ESTIMATOR
    const int64_t kx = d->kx;
    putBytes(w, d->xin, sizeof(d->xin));
    putBytes(w, d->xout, sizeof(d->xout));
    putBytes(w, &kx, sizeof(kx));
    putBytes(w, d->flags, sizeof(d->flags));
#endif
}

Status model_restoreState(ModelInstance *comp, StateReader *r) {
    CtrlData *d = CD;
    int64_t k = 0;
    getBytes(r, &k, sizeof(k));
#ifdef CTRL_ESTIMATOR
    double xin[N_XF], xout[N_XF], flags[3];
    int64_t kx = 0;
    getBytes(r, xin, sizeof(xin));
    getBytes(r, xout, sizeof(xout));
    getBytes(r, &kx, sizeof(kx));
    getBytes(r, flags, sizeof(flags));
#endif
    if (!r->ok) { logError(comp, "controller: the FMU state is truncated."); return ST_ERR; }
    d->k = k;
#ifdef CTRL_ESTIMATOR
    memcpy(d->xin, xin, sizeof(xin));
    memcpy(d->xout, xout, sizeof(xout));
    d->kx = (long)kx;
    memcpy(d->flags, flags, sizeof(flags));
#endif
    return ST_OK;
}

/* ---- directional derivatives -------------------------------------------------
 * The command is held between samples and follows the latest inputs at a sample
 * instant (in initialisation, the sample at t0): there its partial derivatives
 * are CasADi's Jacobian of the law (and estimator) w.r.t. the inputs, by its
 * forward derivative generated from the same function (CTRL_JAC, one column per
 * call); between samples they are 0.  The reference
 * outputs q_d.* are a row of the table: 0. */
static int jacColumn(unsigned vr) {
#ifdef CTRL_ESTIMATOR
    /* the visibility flags are Booleans: no derivative w.r.t. them (real knowns only) */
    if (vr >= VR_VISIBLE && vr < VR_RPY) return -1;
    if (vr >= VR_MARKERS && vr < VR_MARKERS + N_SENSOR_IN) return (int)(vr - VR_MARKERS);
#endif
    if (vr >= VR_Q && vr < VR_Q + 2 * N_Q) return N_SENSOR_IN + (int)(vr - VR_Q);
    return -1;
}

static int jacRow(unsigned vr) {
    if (vr >= VR_U && vr < VR_U + N_U) return (int)(vr - VR_U);
#ifdef CTRL_ESTIMATOR
    if (vr >= VR_QHAT && vr < VR_QHAT + N_Q) return N_U + (int)(vr - VR_QHAT);
#endif
    return -1;
}

static bool atSample(ModelInstance *comp) {
    return CD->k > 0 && fabs(TIME - sampleTime(comp, CD->k - 1)) <= EVENT_EPS;
}

static Status partial(ModelInstance *comp, const char *f, unsigned unknown, unsigned known,
                      double *d) {
    const int row = jacRow(unknown), col = jacColumn(known);
    const bool ref = unknown >= VR_QREF && unknown < VR_QREF + N_Q;
    if (row < 0 && !ref)
        return refuseDerivative(comp, f, unknown, "an unknown (an output p_cmd"
#ifdef CTRL_ESTIMATOR
                                ", q_hat"
#endif
                                " or q_d)");
    if (col < 0)
        return refuseDerivative(comp, f, known, "a known (a real input)");
    *d = ref || !atSample(comp) ? 0.0 : CD->jac[col * CTRL_JAC_ROWS + row];
    return ST_OK;
}

Status model_directionalDerivative(ModelInstance *comp, const char *f, bool adjoint,
                                   const unsigned unknowns[], size_t nUnknowns,
                                   const unsigned knowns[], size_t nKnowns,
                                   const double seed[], double sens[]) {
    CtrlData *d = CD;
    /* the point the getters would show (in initialisation: the sample at t0 of the
     * current inputs), then the law's Jacobian there */
    if (!(comp->state & (ST_ERROR | ST_STEP_FAILED | ST_TERMINATED))) {
        Status s = updateIfDirty(comp);
        if (s != ST_OK) return s;
    }
    if (atSample(comp)) {           /* the Jacobian column by column (unit seeds) */
        double seed[CTRL_JAC_COLS];
        for (int c = 0; c < CTRL_JAC_COLS; c++) {
            memset(seed, 0, sizeof(seed));
            seed[c] = 1.0;
            lawArgs(comp, rowAt(comp, sampleTime(comp, d->k - 1)));
            d->arg[CTRL_N_ARGS] = seed;     /* after the law's own arguments */
            d->res[0] = &d->jac[c * CTRL_JAC_ROWS];
            if (CTRL_JAC(d->arg, d->res, d->iw, d->w, 0)) {
                logError(comp, "%s: evaluation of the law's derivative failed at t = %g.", f,
                         TIME);
                return ST_ERR;
            }
        }
    }
    return productOfPartials(comp, f, adjoint, unknowns, nUnknowns, knowns, nKnowns, seed,
                             sens, partial);
}
