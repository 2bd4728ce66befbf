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

typedef struct {
    const double *arg[PLANT_SZ_ARG];
    double *res[PLANT_SZ_RES];
    casadi_int iw[PLANT_SZ_IW > 0 ? PLANT_SZ_IW : 1];
    double w[PLANT_SZ_W > 0 ? PLANT_SZ_W : 1];
    double xnext[NX > 0 ? NX : 1];
    double residual;
    double t;           /* the time passed to the generated functions */
    bool dxStale;       /* co-simulation: der(x) not computed since the states changed */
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
    d->arg[0] = &comp->v[VR_X0];
    d->arg[1] = &comp->v[VR_U0];
    d->arg[2] = &comp->v[VR_P0];
    d->t = TIME;
#if PLANT_TIME_ARG
    d->arg[3] = &d->t;
#endif
    d->res[0] = &comp->v[VR_Y0];
    if (PLANT_OUTPUT(d->arg, d->res, d->iw, d->w, 0)) {
        logError(comp, "plant: evaluation of the output function failed at t = %g.", TIME);
        return ST_ERR;
    }
    if (!allFinite(&comp->v[VR_Y0], NY)) {
        logError(comp, "plant: outputs are not finite at t = %g.", TIME);
        return ST_ERR;
    }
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
