/*
 * softpcc pressure regulator (Festo VEAB-like), N_CH independent channels.
 *
 * Per channel, sampled at the internal rate fs (time events at t0 + k/fs):
 *   u_k = clamp(p_cmd(t_k), p_min, p_max)            saturation
 *   d_k = u_{k-D},  D = round(delay * fs)             transport delay (ring buffer)
 *   r_k = r_{k-1} + clamp(d_k - r_{k-1}, +-rate/fs)   rate limit
 * and r held between samples drives a continuous linear lag:
 *   order 1:  p' = (r - p) / tau                      (dp' = -dp / tau, dp stays 0)
 *   order 2:  p' = dp,  dp' = (r - p) / tau^2 - 2 zeta dp / tau
 * Before t0 the regulator is at rest at the start value of p (history = p).
 * Co-simulation integrates the lag exactly (matrix exponential of the
 * linear system with r held), model exchange exposes p, dp as states.
 *
 * Model exchange with sample_events = on_change takes the samples lazily: a
 * sample only writes the command into the delay line, which the FMU can do
 * later with the command as it was then, as long as it knows that value.  It
 * holds the command as last set (held[]): a command set to another value (in
 * Event or Continuous-Time Mode) first makes every earlier sample take the
 * old one.  Time events are then only needed where r changes -- the first
 * sample whose delayed command differs from r -- and at the latest D samples
 * after the last event, since a command set in Continuous-Time Mode after it
 * reaches r D samples after its first sample, never earlier.  The samples, r
 * and so the derivatives are those of an event at every sample for a command
 * that changes at events or communication points (a sampled controller's);
 * a continuously varying one is held between the settings the FMU sees
 * (every_sample samples it at each sample instant).
 */
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "model.h"

typedef struct {
    double *buf;        /* N_CH * (D + 1) ring buffer of saturated commands */
    long D;             /* delay in samples (<= 1e7 by the parameter ranges) */
    int64_t k;          /* index of the next sample (64 bits also where long has 32) */
    double r[N_CH];     /* delayed, rate-limited command held between samples */
    double held[N_CH];  /* on_change: the command as last set, for the samples not yet taken */
} RegData;

#define RD ((RegData *)comp->data)
#define V(vr) (comp->v[vr])

Status model_instantiate(ModelInstance *comp) {
    comp->data = calloc(1, sizeof(RegData));
    if (!comp->data) { logError(comp, "regulator: out of memory"); return ST_ERR; }
    return ST_OK;
}

void model_free(ModelInstance *comp) {
    if (!comp->data) return;
    free(RD->buf);
    free(comp->data);
    comp->data = NULL;
}

static int order(ModelInstance *comp) { return V(VR_ORDER) > 1.5 ? 2 : 1; }

/* sample_events = on_change (enumeration value 1) in model exchange */
static bool lazy(ModelInstance *comp) {
    return comp->type == IF_MODEL_EXCHANGE && V(VR_SAMPLE_EVENTS) > 0.5;
}

static void takeCommand(ModelInstance *comp);
static Status lazyEvent(ModelInstance *comp);

/* the lag's right-hand side: linear in (p, dp, r), so that the same expression
 * evaluated on a seed (with r = 0) is its directional derivative */
static void lag(ModelInstance *comp, double p, double dp, double r, double *der_p,
                double *der_dp) {
    const double tau = V(VR_TAU), zeta = V(VR_ZETA);
    if (order(comp) == 1) {
        *der_p = (r - p) / tau;
        *der_dp = -dp / tau;
    } else {
        *der_p = dp;
        *der_dp = (r - p) / (tau * tau) - 2.0 * zeta * dp / tau;
    }
}

Status model_calculateValues(ModelInstance *comp) {
    /* on_change: a command set in Event Mode is taken now (the importer reads
     * the next time event after this); in Continuous-Time Mode its samples
     * wait for the next event */
    if (lazy(comp) && (comp->state & ST_EVENT)) {
        if (lazyEvent(comp) != ST_OK) return ST_ERR;
    } else if (lazy(comp) && (comp->state & ST_CONTINUOUS)) {
        takeCommand(comp);
    }
    for (int i = 0; i < N_CH; i++)
        lag(comp, V(VR_P + i), V(VR_DP + i), RD->r[i], &V(VR_DER_P + i), &V(VR_DER_DP + i));
    return ST_OK;
}

/* ring-buffer slot of sample k (k - D < 0 reads the rest value the line starts with) */
static int64_t slot(const RegData *d, int64_t k) {
    const int64_t L = d->D + 1;
    return (k % L + L) % L;
}

/* the sample d->k of the command cmd[] */
static void sample(ModelInstance *comp, const double *cmd) {
    RegData *d = RD;
    const int64_t L = d->D + 1;
    const int64_t w = slot(d, d->k), rd = slot(d, d->k - d->D);
    const double fs = V(VR_FS), dmax = V(VR_RATE) / fs;
    for (int i = 0; i < N_CH; i++) {
        d->buf[i * L + w] = clampd(cmd[i], V(VR_P_MIN), V(VR_P_MAX));
        const double delayed = d->buf[i * L + rd];
        d->r[i] += clampd(delayed - d->r[i], -dmax, dmax);
    }
    d->k++;
}

/* sample instants by index, never by accumulation */
static double sampleTime(ModelInstance *comp, int64_t k) {
    return comp->startTime + (double)k / V(VR_FS);
}

/* on_change: a command other than the held one is set at TIME -- the samples
 * before TIME took the held one (a sample at TIME takes the new one, as in
 * co-simulation); bounded, since the importer stops at the events scheduled
 * at most D samples apart */
static void takeCommand(ModelInstance *comp) {
    RegData *d = RD;
    bool changed = false;
    for (int i = 0; i < N_CH; i++) changed |= V(VR_P_CMD + i) != d->held[i];
    if (!changed) return;
    for (long n = 0; n <= d->D + 1 && sampleTime(comp, d->k) < TIME - EVENT_EPS; n++)
        sample(comp, d->held);
    for (int i = 0; i < N_CH; i++) d->held[i] = V(VR_P_CMD + i);
}

/* on_change: the next time event, at the first sample where r changes with the
 * held command (its delayed value is in the line for the next D samples), at the
 * latest D samples on (a command set later reaches r no earlier) */
static void scheduleNextChange(ModelInstance *comp) {
    const RegData *d = RD;
    const int64_t L = d->D + 1;
    const double dmax = V(VR_RATE) / V(VR_FS);
    int64_t j = d->k;
    for (; j < d->k + d->D; j++) {
        bool moves = false;
        for (int i = 0; i < N_CH && !moves; i++) {
            const int64_t src = j - d->D;   /* < d->k: written; else the held command */
            const double delayed = src < d->k ? d->buf[i * L + slot(d, src)]
                                              : clampd(d->held[i], V(VR_P_MIN), V(VR_P_MAX));
            moves = d->r[i] + clampd(delayed - d->r[i], -dmax, dmax) != d->r[i];
        }
        if (moves) break;
    }
    comp->nextEventTimeDefined = true;
    comp->nextEventTime = sampleTime(comp, j);
}

/* on_change in Event Mode at TIME: the samples up to now, the next time event
 * (the time may have been set arbitrarily far: the catch-up is bounded) */
static Status lazyEvent(ModelInstance *comp) {
    if (checkTimeResolution(comp, "regulator", V(VR_FS), TIME) != ST_OK) return ST_ERR;
    if (checkEventCount(comp, "regulator", (TIME - sampleTime(comp, RD->k)) * V(VR_FS)) != ST_OK)
        return ST_ERR;
    takeCommand(comp);
    while (sampleTime(comp, RD->k) <= TIME + EVENT_EPS) sample(comp, RD->held);
    scheduleNextChange(comp);
    return ST_OK;
}

Status model_checkStep(ModelInstance *comp, double h) {
    if (checkTimeResolution(comp, "regulator", V(VR_FS), TIME + h) != ST_OK) return ST_ERR;
    return checkEventCount(comp, "regulator", h * V(VR_FS));
}

Status model_initialize(ModelInstance *comp) {
    RegData *d = RD;
    if (!(V(VR_P_MIN) < V(VR_P_MAX))) {
        logError(comp, "regulator: p_min (%g) must be below p_max (%g).", V(VR_P_MIN), V(VR_P_MAX));
        return ST_ERR;
    }
    if (V(VR_ORDER) != 1.0 && V(VR_ORDER) != 2.0) {
        logError(comp, "regulator: order must be 1 or 2, not %g.", V(VR_ORDER));
        return ST_ERR;
    }
    if (checkTimeResolution(comp, "regulator", V(VR_FS), comp->startTime) != ST_OK)
        return ST_ERR;
    d->D = lround(V(VR_DELAY) * V(VR_FS));
    const long L = d->D + 1;
    free(d->buf);
    d->buf = (double *)malloc((size_t)(N_CH * L) * sizeof(double));
    if (!d->buf) { logError(comp, "regulator: out of memory (delay buffer)."); return ST_ERR; }
    for (int i = 0; i < N_CH; i++) {
        const double p0 = clampd(V(VR_P + i), V(VR_P_MIN), V(VR_P_MAX));
        for (long j = 0; j < L; j++) d->buf[i * L + j] = p0;
        d->r[i] = p0;
        d->held[i] = V(VR_P_CMD + i);
    }
    d->k = 0;
    sample(comp, &V(VR_P_CMD));         /* the sample at t0 */
    comp->nextEventTimeDefined = true;
    comp->nextEventTime = sampleTime(comp, d->k);
    if (lazy(comp)) scheduleNextChange(comp);
    return model_calculateValues(comp);
}

Status model_eventUpdate(ModelInstance *comp) {
    /* model exchange may jump the time arbitrarily far: bound the catch-up */
    if (checkTimeResolution(comp, "regulator", V(VR_FS), TIME) != ST_OK) return ST_ERR;
    if (checkEventCount(comp, "regulator", (TIME - sampleTime(comp, RD->k)) * V(VR_FS)) != ST_OK)
        return ST_ERR;
    if (lazy(comp)) return lazyEvent(comp);
    while (sampleTime(comp, RD->k) <= TIME + EVENT_EPS) sample(comp, &V(VR_P_CMD));
    comp->nextEventTimeDefined = true;
    comp->nextEventTime = sampleTime(comp, RD->k);
    return ST_OK;
}

/* exp(A) of a 3x3 matrix by scaling and squaring with a Taylor series */
static void expm3(const double A[3][3], double E[3][3]) {
    double norm = 0;
    for (int i = 0; i < 3; i++) {
        double s = 0;
        for (int j = 0; j < 3; j++) s += fabs(A[i][j]);
        if (s > norm) norm = s;
    }
    int sq = 0;
    while (norm > 0.5 && sq < 60) { norm *= 0.5; sq++; }
    const double scale = ldexp(1.0, -sq);
    double X[3][3], T[3][3], N[3][3];
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) {
            X[i][j] = A[i][j] * scale;
            E[i][j] = T[i][j] = (i == j) ? 1.0 : 0.0;
        }
    for (int n = 1; n <= 18; n++) {     /* T <- T X / n ; E += T */
        for (int i = 0; i < 3; i++)
            for (int j = 0; j < 3; j++) {
                double s = 0;
                for (int l = 0; l < 3; l++) s += T[i][l] * X[l][j];
                N[i][j] = s / n;
            }
        memcpy(T, N, sizeof(T));
        for (int i = 0; i < 3; i++)
            for (int j = 0; j < 3; j++) E[i][j] += T[i][j];
    }
    for (int s = 0; s < sq; s++) {
        for (int i = 0; i < 3; i++)
            for (int j = 0; j < 3; j++) {
                double acc = 0;
                for (int l = 0; l < 3; l++) acc += E[i][l] * E[l][j];
                N[i][j] = acc;
            }
        memcpy(E, N, sizeof(N));
    }
}

Status model_advance(ModelInstance *comp, double h) {
    const double tau = V(VR_TAU), zeta = V(VR_ZETA);
    if (order(comp) == 1) {
        const double a = exp(-h / tau);
        for (int i = 0; i < N_CH; i++) {
            const double r = RD->r[i];
            V(VR_P + i) = r + (V(VR_P + i) - r) * a;
            V(VR_DP + i) *= a;
        }
    } else {
        const double wn = 1.0 / tau;
        const double A[3][3] = {{0.0, h, 0.0},
                                {-wn * wn * h, -2.0 * zeta * wn * h, wn * wn * h},
                                {0.0, 0.0, 0.0}};
        double E[3][3];
        expm3(A, E);
        for (int i = 0; i < N_CH; i++) {
            const double p = V(VR_P + i), dp = V(VR_DP + i), r = RD->r[i];
            V(VR_P + i) = E[0][0] * p + E[0][1] * dp + E[0][2] * r;
            V(VR_DP + i) = E[1][0] * p + E[1][1] * dp + E[1][2] * r;
        }
    }
    return ST_OK;
}

Status model_prepareGet(ModelInstance *comp, const unsigned vr[], size_t nvr) {
    (void)comp; (void)vr; (void)nvr;    /* every variable is computed eagerly */
    return ST_OK;
}

/* FMU state: the delay line (its length, write index and samples), the
 * held, rate-limited set points and (on_change) the command as last set */
void model_saveState(ModelInstance *comp, StateWriter *w) {
    const RegData *d = RD;
    const int64_t D = d->buf ? (int64_t)d->D : -1;     /* -1: no delay line yet */
    putBytes(w, &D, sizeof(D));
    putBytes(w, &d->k, sizeof(d->k));
    putBytes(w, d->r, sizeof(d->r));
    putBytes(w, d->held, sizeof(d->held));
    if (d->buf) putBytes(w, d->buf, (size_t)N_CH * (size_t)(d->D + 1) * sizeof(double));
}

Status model_restoreState(ModelInstance *comp, StateReader *r) {
    RegData *d = RD;
    int64_t D = 0, k = 0;
    double rr[N_CH], held[N_CH];
    getBytes(r, &D, sizeof(D));
    getBytes(r, &k, sizeof(k));
    getBytes(r, rr, sizeof(rr));
    getBytes(r, held, sizeof(held));
    const size_t n = D >= 0 ? (size_t)N_CH * (size_t)(D + 1) : 0;
    if (!r->ok || D < -1 || D > 100000000 || r->n - r->pos != n * sizeof(double)) {
        logError(comp, "regulator: the FMU state's delay line does not fit.");
        return ST_ERR;
    }
    double *buf = NULL;
    if (D >= 0) {
        buf = (double *)malloc(n * sizeof(double));
        if (!buf) { logError(comp, "regulator: out of memory (delay buffer)."); return ST_ERR; }
        getBytes(r, buf, n * sizeof(double));
    }
    free(d->buf);
    d->buf = buf;
    d->D = D >= 0 ? (long)D : 0;
    d->k = k;
    memcpy(d->r, rr, sizeof(rr));
    memcpy(d->held, held, sizeof(held));
    return ST_OK;
}

/* ---- directional derivatives -------------------------------------------------
 * After initialisation the set point r is a discrete state, held between the
 * delay line's samples: der(p), der(p_rate) depend on the states p, p_rate only
 * (through the lag, linear: its own expression on the seed), the delivered p is
 * the state itself, and nothing depends on the command p_cmd at this instant
 * (it reaches r through the delay line, at a later sample).  In initialisation
 * the delay line is being filled from p and p_cmd (saturation, rate limit), a
 * piecewise-linear map this model does not differentiate: refused. */
typedef enum { R_NONE, R_P, R_DP, R_DER_P, R_DER_DP, R_CMD } RegVar;

static RegVar regVar(unsigned vr, int *ch) {
    static const struct { unsigned first; RegVar kind; } blocks[] = {
        {VR_P, R_P}, {VR_DP, R_DP}, {VR_DER_P, R_DER_P}, {VR_DER_DP, R_DER_DP}, {VR_P_CMD, R_CMD}};
    for (size_t b = 0; b < sizeof(blocks) / sizeof(blocks[0]); b++) {
        if (vr >= blocks[b].first && vr < blocks[b].first + N_CH) {
            *ch = (int)(vr - blocks[b].first);
            return blocks[b].kind;
        }
    }
    return R_NONE;
}

static Status partial(ModelInstance *comp, const char *f, unsigned unknown, unsigned known,
                      double *d) {
    int i = 0, j = 0;
    const RegVar u = regVar(unknown, &i), k = regVar(known, &j);
    if (comp->state & (ST_INSTANTIATED | ST_INIT)) {
        logError(comp, "%s: the regulator's derivatives are defined after initialisation "
                 "(its delay line is filled from p and p_cmd when it ends).", f);
        return ST_ERR;
    }
    if (u == R_NONE || u == R_CMD)
        return refuseDerivative(comp, f, unknown, "an unknown (a pressure, its rate or "
                                "their derivatives)");
    if (k == R_NONE || k == R_DER_P || k == R_DER_DP)
        return refuseDerivative(comp, f, known, "a known (a state p, p_rate or a command "
                                "p_cmd)");
    *d = 0.0;
    if (k == R_CMD || i != j) return ST_OK;
    const double sp = k == R_P ? 1.0 : 0.0, sdp = k == R_DP ? 1.0 : 0.0;
    double der_p, der_dp;
    lag(comp, sp, sdp, 0.0, &der_p, &der_dp);
    *d = u == R_P ? sp : u == R_DP ? sdp : u == R_DER_P ? der_p : der_dp;
    return ST_OK;
}

Status model_directionalDerivative(ModelInstance *comp, const char *f, bool adjoint,
                                   const unsigned unknowns[], size_t nUnknowns,
                                   const unsigned knowns[], size_t nKnowns,
                                   const double seed[], double sens[]) {
    return productOfPartials(comp, f, adjoint, unknowns, nUnknowns, knowns, nKnowns, seed,
                             sens, partial);
}
