/*
 * softpcc plant -- the thin model of a CasADi-generated plant.
 *
 * The equations live in the generated file plant_casadi.c (functions
 * PLANT_ODE, PLANT_OUTPUT and PLANT_STEP, named in config.h with the FMU's
 * model identifier as prefix).  Variable layout (contiguous blocks of value
 * references, see config.h): parameters VR_P0.., inputs VR_U0.., outputs
 * VR_Y0.., states VR_X0.., derivatives VR_DX0.., initial states VR_XS0..
 * (parameters, copied into the states at initialisation), plus the integrator
 * parameters VR_H_MAX (largest sub-step) and VR_STEP_TOL (residual bound).
 */
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "model.h"
#include "plant_casadi.h"

#define CAT_(a, b) a##b
#define CAT(a, b) CAT_(a, b)

#define MAX_HALVINGS 4

/* PLANT_TIME_ARG (config.h): the generated functions take the time as their
 * last input (the plant's disturbance schedule, softpcc.model.plant) */
#ifndef PLANT_TIME_ARG
#define PLANT_TIME_ARG 0
#endif

/* PLANT_OUTPUT_DEPENDS_ON_INPUT (config.h): 0 when the outputs are a function of the
 * states, the parameters and the time only (SymbolicModel.output_depends_on_input);
 * then an update that follows a change of the inputs alone (the importer's set before
 * every doStep) finds the outputs it would compute already there */
#ifndef PLANT_OUTPUT_DEPENDS_ON_INPUT
#define PLANT_OUTPUT_DEPENDS_ON_INPUT 1
#endif

typedef struct {
    const double *arg[PLANT_SZ_ARG];
    double *res[PLANT_SZ_RES];
    casadi_int iw[PLANT_SZ_IW > 0 ? PLANT_SZ_IW : 1];
    double w[PLANT_SZ_W > 0 ? PLANT_SZ_W : 1];
    double xnext[NX > 0 ? NX : 1];
    double residual;
    double t;           /* the time passed to the generated functions */
    bool dxStale;       /* co-simulation: der(x) not computed since the states changed */
    /* directional derivatives: seeds (or weights) and results by block */
    double sx[NX > 0 ? NX : 1], su[NU > 0 ? NU : 1], sp[NP > 0 ? NP : 1];
    double rx[NX > 0 ? NX : 1], ru[NU > 0 ? NU : 1], rp[NP > 0 ? NP : 1];
    double ry[NY > 0 ? NY : 1], rdx[NX > 0 ? NX : 1];
    /* the states, parameters and time the outputs in comp->v were computed from */
    bool yValid;
    double yx[NX > 0 ? NX : 1], yp[NP > 0 ? NP : 1], yt;
} PlantData;

#define D ((PlantData *)comp->data)

Status model_instantiate(ModelInstance *comp) {
    comp->data = calloc(1, sizeof(PlantData));
    if (!comp->data) { logError(comp, "out of memory"); return ST_ERR; }
    CAT(PLANT_ODE, _incref)();
    CAT(PLANT_OUTPUT, _incref)();
    CAT(PLANT_STEP, _incref)();
    return ST_OK;
}

void model_free(ModelInstance *comp) {
    if (!comp->data) return;
    CAT(PLANT_ODE, _decref)();
    CAT(PLANT_OUTPUT, _decref)();
    CAT(PLANT_STEP, _decref)();
    free(comp->data);
    comp->data = NULL;
}

static bool allFinite(const double *x, size_t n) {
    for (size_t i = 0; i < n; i++) if (!isfinite(x[i])) return false;
    return true;
}

static Status evalDerivatives(ModelInstance *comp) {
    PlantData *d = D;
    d->arg[0] = &comp->v[VR_X0];
    d->arg[1] = &comp->v[VR_U0];
    d->arg[2] = &comp->v[VR_P0];
    d->t = TIME;
#if PLANT_TIME_ARG
    d->arg[3] = &d->t;
#endif
    d->res[0] = &comp->v[VR_DX0];
    logEvaluation(comp, "ode");
    if (PLANT_ODE(d->arg, d->res, d->iw, d->w, 0)) {
        logError(comp, "plant: evaluation of the ode function failed at t = %g.", TIME);
        return ST_ERR;
    }
    if (!allFinite(&comp->v[VR_DX0], NX)) {
        logError(comp, "plant: derivatives are not finite at t = %g.", TIME);
        return ST_ERR;
    }
    d->dxStale = false;
    return ST_OK;
}

/* Were the outputs in comp->v computed from the present states, parameters and time
 * (compared bit for bit)?  Never where they depend on the inputs. */
static bool outputsCurrent(ModelInstance *comp) {
#if PLANT_OUTPUT_DEPENDS_ON_INPUT
    (void)comp;
    return false;
#else
    const PlantData *d = D;
    return d->yValid && memcmp(&d->yt, &TIME, sizeof(double)) == 0
        && memcmp(d->yx, &comp->v[VR_X0], NX * sizeof(double)) == 0
        && (NP == 0 || memcmp(d->yp, &comp->v[VR_P0], NP * sizeof(double)) == 0);
#endif
}

static void rememberOutputs(ModelInstance *comp) {
    PlantData *d = D;
    memcpy(d->yx, &comp->v[VR_X0], NX * sizeof(double));
    if (NP > 0) memcpy(d->yp, &comp->v[VR_P0], NP * sizeof(double));
    d->yt = TIME;
    d->yValid = true;
}

/* Outputs always; the derivatives only where they are used.  In
 * co-simulation der(x) are locals that an importer rarely reads, and the ODE
 * (a symbolic solve with M(q)) costs as much as a third of a step, so there
 * they are computed when read (model_prepareGet). */
Status model_calculateValues(ModelInstance *comp) {
    PlantData *d = D;
    if (comp->type == IF_CO_SIMULATION) {
        d->dxStale = true;
    } else {
        Status s = evalDerivatives(comp);
        if (s != ST_OK) return s;
    }
    if (outputsCurrent(comp)) return ST_OK;
    d->arg[0] = &comp->v[VR_X0];
    d->arg[1] = &comp->v[VR_U0];
    d->arg[2] = &comp->v[VR_P0];
    d->t = TIME;
#if PLANT_TIME_ARG
    d->arg[3] = &d->t;
#endif
    d->res[0] = &comp->v[VR_Y0];
    d->yValid = false;
    if (PLANT_OUTPUT(d->arg, d->res, d->iw, d->w, 0)) {
        logError(comp, "plant: evaluation of the output function failed at t = %g.", TIME);
        return ST_ERR;
    }
    if (!allFinite(&comp->v[VR_Y0], NY)) {
        logError(comp, "plant: outputs are not finite at t = %g.", TIME);
        return ST_ERR;
    }
    rememberOutputs(comp);
    return ST_OK;
}

Status model_prepareGet(ModelInstance *comp, const unsigned vr[], size_t nvr) {
    if (!D->dxStale) return ST_OK;
    for (size_t i = 0; i < nvr; i++)
        if (vr[i] >= VR_DX0 && vr[i] < VR_DX0 + NX) return evalDerivatives(comp);
    return ST_OK;
}

Status model_initialize(ModelInstance *comp) {
    comp->nextEventTimeDefined = false;
    D->yValid = false;   /* the start values of the outputs were not computed here */
    /* the states start at their parameters <state>_start (block VR_XS0..) */
    memcpy(&comp->v[VR_X0], &comp->v[VR_XS0], NX * sizeof(double));
    if (!allFinite(&comp->v[VR_X0], NX)) {
        logError(comp, "plant: initial states are not finite.");
        return ST_ERR;
    }
    return model_calculateValues(comp);
}

Status model_eventUpdate(ModelInstance *comp) {
    comp->nextEventTimeDefined = false;   /* no time events */
    return ST_OK;
}

/* one implicit step of size h from time t, halved up to MAX_HALVINGS times on failure */
static Status subStep(ModelInstance *comp, double h, double t, int depth) {
    PlantData *d = D;
    double hh = h;
    d->arg[0] = &comp->v[VR_X0];
    d->arg[1] = &comp->v[VR_U0];
    d->arg[2] = &comp->v[VR_P0];
    d->arg[3] = &hh;
    d->t = t;
#if PLANT_TIME_ARG
    d->arg[4] = &d->t;
#endif
    d->res[0] = d->xnext;
    d->res[1] = &d->residual;
    int rc = PLANT_STEP(d->arg, d->res, d->iw, d->w, 0);
    const double tol = comp->v[VR_STEP_TOL];
    if (rc == 0 && allFinite(d->xnext, NX) && isfinite(d->residual) && d->residual <= tol) {
        memcpy(&comp->v[VR_X0], d->xnext, NX * sizeof(double));
        comp->nSteps++;
        return ST_OK;
    }
    if (depth >= MAX_HALVINGS) {
        logError(comp, "plant: integration step failed at t = %g: residual %g > step_tol %g "
                 "even with step size %g (after %d halvings).",
                 TIME, d->residual, tol, h, depth);
        return ST_ERR;
    }
    Status s = subStep(comp, 0.5 * h, t, depth + 1);
    if (s != ST_OK) return s;
    return subStep(comp, 0.5 * h, t + 0.5 * h, depth + 1);
}

/* number of sub-steps of a step h: computed in double, so that no h can
 * overflow an integer conversion (h / h_max may be up to 1e308 / 1e-9) */
static double nSubSteps(ModelInstance *comp, double h) {
    const double n = ceil(h / comp->v[VR_H_MAX] - 1e-9);
    return n < 1 ? 1 : n;
}

Status model_checkStep(ModelInstance *comp, double h) {
    const double n = nSubSteps(comp, h);
    if (!(n <= MAX_SUBSTEPS_PER_STEP)) {
        logError(comp, "plant: a step of %g s needs %g sub-steps of at most h_max = %g s, more "
                 "than the %g allowed per step; use shorter communication steps or a larger "
                 "h_max.", h, n, comp->v[VR_H_MAX], MAX_SUBSTEPS_PER_STEP);
        return ST_ERR;
    }
    return ST_OK;
}

Status model_advance(ModelInstance *comp, double h) {
    const double nd = nSubSteps(comp, h);
    if (!(nd <= MAX_SUBSTEPS_PER_STEP)) return model_checkStep(comp, h);
    const int32_t n = (int32_t)nd;      /* exact: nd is an integer <= 1e5 */
    const double hs = h / (double)n;
    for (int32_t i = 0; i < n; i++) {
        Status s = subStep(comp, hs, TIME + i * hs, 0);
        if (s != ST_OK) return s;
    }
    return ST_OK;
}

/* FMU state: the states, inputs and derivatives are in comp->v; the plant adds
 * whether der(x) is stale and the last step's residual */
void model_saveState(ModelInstance *comp, StateWriter *w) {
    const unsigned char stale = D->dxStale ? 1 : 0;
    putBytes(w, &stale, 1);
    putBytes(w, &D->residual, sizeof(double));
}

Status model_restoreState(ModelInstance *comp, StateReader *r) {
    unsigned char stale = 0;
    double residual = 0;
    getBytes(r, &stale, 1);
    if (!getBytes(r, &residual, sizeof(double))) {
        logError(comp, "plant: the FMU state is truncated.");
        return ST_ERR;
    }
    D->dxStale = stale != 0;
    D->residual = residual;
    D->yValid = false;   /* the restored outputs may predate their states (a dirty state) */
    return ST_OK;
}


/* ---- directional derivatives (CasADi's forward and reverse AD) --------------- */

/* B_SOLVER: the integrator's parameters h_max, step_tol (no equation depends on them) */
typedef enum { B_NONE, B_STATE, B_INPUT, B_PARAM, B_START, B_SOLVER, B_DER, B_OUTPUT } Block;

static Block blockOf(unsigned vr, int *k) {
    if (vr >= VR_X0 && vr < VR_X0 + NX) { *k = (int)(vr - VR_X0); return B_STATE; }
    if (vr >= VR_U0 && vr < VR_U0 + NU) { *k = (int)(vr - VR_U0); return B_INPUT; }
    if (NP > 0 && vr >= VR_P0 && vr < VR_P0 + NP) { *k = (int)(vr - VR_P0); return B_PARAM; }
    if (vr >= VR_XS0 && vr < VR_XS0 + NX) { *k = (int)(vr - VR_XS0); return B_START; }
    if (vr == VR_H_MAX || vr == VR_STEP_TOL) { *k = 0; return B_SOLVER; }
    if (vr >= VR_DX0 && vr < VR_DX0 + NX) { *k = (int)(vr - VR_DX0); return B_DER; }
    if (vr >= VR_Y0 && vr < VR_Y0 + NY) { *k = (int)(vr - VR_Y0); return B_OUTPUT; }
    return B_NONE;
}

/* the states equal their start parameters until initialisation ends */
static bool startsAreStates(ModelInstance *comp) {
    return (comp->state & (ST_INSTANTIATED | ST_INIT)) != 0;
}

static Status checkVariables(ModelInstance *comp, const char *f, const unsigned unknowns[],
                             size_t nUnknowns, const unsigned knowns[], size_t nKnowns,
                             bool *ode, bool *out) {
    int k;
    *ode = *out = false;
    if ((nUnknowns > 0 && !unknowns) || (nKnowns > 0 && !knowns)) {
        logError(comp, "%s: NULL argument.", f);
        return ST_ERR;
    }
    for (size_t i = 0; i < nUnknowns; i++) {
        const Block b = blockOf(unknowns[i], &k);
        if (b == B_DER) *ode = true;
        else if (b == B_OUTPUT) *out = true;
        else if (b != B_STATE) {
            logError(comp, "%s: value reference %u (%s) is not an unknown (an output, a state "
                     "derivative or a state).", f, unknowns[i],
                     unknowns[i] < N_VARS ? VARS[unknowns[i]].name : "unknown");
            return ST_ERR;
        }
    }
    for (size_t j = 0; j < nKnowns; j++) {
        const Block b = blockOf(knowns[j], &k);
        if (b != B_STATE && b != B_INPUT && b != B_PARAM && b != B_START && b != B_SOLVER) {
            logError(comp, "%s: value reference %u (%s) is not a known (a state, an input or "
                     "a model parameter).", f, knowns[j],
                     knowns[j] < N_VARS ? VARS[knowns[j]].name : "unknown");
            return ST_ERR;
        }
    }
    return ST_OK;
}

/* t_at: where the time goes with PLANT_TIME_ARG, after the function's own inputs
 * (forward: x, u, p, dx, du, dp, t -> 6; adjoint: x, u, p, w, t -> 4) */
static Status callDerivative(ModelInstance *comp, const char *f,
                             int (*fun)(const double **, double **, casadi_int *, double *, int),
                             const double *a3, double *r0, double *r1, double *r2, int t_at) {
    PlantData *d = D;
    d->arg[0] = &comp->v[VR_X0];
    d->arg[1] = &comp->v[VR_U0];
    d->arg[2] = &comp->v[VR_P0];
    d->arg[3] = a3;
    d->arg[4] = d->su;
    d->arg[5] = d->sp;
    d->t = TIME;
#if PLANT_TIME_ARG
    d->arg[t_at] = &d->t;
#else
    (void)t_at;
#endif
    d->res[0] = r0;
    if (r1) d->res[1] = r1;
    if (r2) d->res[2] = r2;
    if (fun(d->arg, d->res, d->iw, d->w, 0)) {
        logError(comp, "%s: evaluation of the derivative failed at t = %g.", f, TIME);
        return ST_ERR;
    }
    return ST_OK;
}

static Status forward(ModelInstance *comp, const char *f, const unsigned unknowns[],
                      size_t nUnknowns, const unsigned knowns[], size_t nKnowns,
                      const double seed[], double sens[], bool ode, bool out) {
    PlantData *d = D;
    int k;
    memset(d->sx, 0, sizeof(d->sx));
    memset(d->su, 0, sizeof(d->su));
    memset(d->sp, 0, sizeof(d->sp));
    for (size_t j = 0; j < nKnowns; j++) {
        switch (blockOf(knowns[j], &k)) {
        case B_STATE: d->sx[k] += seed[j]; break;
        case B_INPUT: d->su[k] += seed[j]; break;
        case B_PARAM: d->sp[k] += seed[j]; break;
        case B_START: if (startsAreStates(comp)) d->sx[k] += seed[j]; break;
        default: break;
        }
    }
    if (ode && callDerivative(comp, f, PLANT_ODE_FWD, d->sx, d->rdx, NULL, NULL, 6) != ST_OK)
        return ST_ERR;
    if (out && callDerivative(comp, f, PLANT_OUTPUT_FWD, d->sx, d->ry, NULL, NULL, 6) != ST_OK)
        return ST_ERR;
    for (size_t i = 0; i < nUnknowns; i++) {
        switch (blockOf(unknowns[i], &k)) {
        case B_DER: sens[i] = d->rdx[k]; break;
        case B_OUTPUT: sens[i] = d->ry[k]; break;
        default: sens[i] = d->sx[k]; break;       /* a state: the identity */
        }
    }
    return ST_OK;
}

static void accumulate(double *acc, const double *add, size_t n) {
    for (size_t i = 0; i < n; i++) acc[i] += add[i];
}

static Status adjoint(ModelInstance *comp, const char *f, const unsigned unknowns[],
                      size_t nUnknowns, const unsigned knowns[], size_t nKnowns,
                      const double seed[], double sens[], bool ode, bool out) {
    PlantData *d = D;
    int k;
    /* weights on der(x) in rdx, on y in ry; the gradient gathers in sx, su, sp */
    double gx[NX > 0 ? NX : 1], gu[NU > 0 ? NU : 1], gp[NP > 0 ? NP : 1];
    memset(gx, 0, sizeof(gx));
    memset(gu, 0, sizeof(gu));
    memset(gp, 0, sizeof(gp));
    memset(d->rdx, 0, sizeof(d->rdx));
    memset(d->ry, 0, sizeof(d->ry));
    for (size_t i = 0; i < nUnknowns; i++) {
        switch (blockOf(unknowns[i], &k)) {
        case B_DER: d->rdx[k] += seed[i]; break;
        case B_OUTPUT: d->ry[k] += seed[i]; break;
        default: gx[k] += seed[i]; break;
        }
    }
    const double *w[2] = {d->rdx, d->ry};
    int (*funs[2])(const double **, double **, casadi_int *, double *, int) =
        {PLANT_ODE_ADJ, PLANT_OUTPUT_ADJ};
    const bool need[2] = {ode, out};
    for (int m = 0; m < 2; m++) {
        if (!need[m]) continue;
        if (callDerivative(comp, f, funs[m], w[m], d->rx, d->ru, d->rp, 4) != ST_OK) return ST_ERR;
        accumulate(gx, d->rx, NX);
        accumulate(gu, d->ru, NU);
        accumulate(gp, d->rp, NP);
    }
    for (size_t j = 0; j < nKnowns; j++) {
        switch (blockOf(knowns[j], &k)) {
        case B_STATE: sens[j] = gx[k]; break;
        case B_INPUT: sens[j] = gu[k]; break;
        case B_PARAM: sens[j] = gp[k]; break;
        case B_START: sens[j] = startsAreStates(comp) ? gx[k] : 0.0; break;
        default: sens[j] = 0.0; break;
        }
    }
    return ST_OK;
}

Status model_directionalDerivative(ModelInstance *comp, const char *f, bool adj,
                                   const unsigned unknowns[], size_t nUnknowns,
                                   const unsigned knowns[], size_t nKnowns,
                                   const double seed[], double sens[]) {
    bool ode, out;
    if (checkVariables(comp, f, unknowns, nUnknowns, knowns, nKnowns, &ode, &out) != ST_OK)
        return ST_ERR;
    const size_t nSeed = adj ? nUnknowns : nKnowns, nSens = adj ? nKnowns : nUnknowns;
    if ((nSeed > 0 && !seed) || (nSens > 0 && !sens)) {
        logError(comp, "%s: NULL seed or sensitivity.", f);
        return ST_ERR;
    }
    if (!allFinite(seed, nSeed)) { logError(comp, "%s: a seed is not finite.", f); return ST_ERR; }
    /* in initialisation the states follow their start parameters (model_initialize);
     * elsewhere the derivatives need only the current states, inputs and parameters,
     * not the outputs an update would also compute */
    if (comp->state & (ST_INSTANTIATED | ST_INIT)) {
        Status s = updateIfDirty(comp);
        if (s != ST_OK) return s;
    }
    logEvaluation(comp, adj ? "adjoint derivative" : "directional derivative");
    Status s = adj ? adjoint(comp, f, unknowns, nUnknowns, knowns, nKnowns, seed, sens, ode, out)
                   : forward(comp, f, unknowns, nUnknowns, knowns, nKnowns, seed, sens, ode, out);
    if (s == ST_OK && !allFinite(sens, nSens)) {
        logError(comp, "%s: the derivatives are not finite at t = %g.", f, TIME);
        return ST_ERR;
    }
    return s;
}
