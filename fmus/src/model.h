/*
 * softpcc FMI layer -- the interface between the shared FMI code
 * (fmi2Functions.c, fmi3Functions.c, common.c, cosimulation.c) and a model.
 *
 * The FMI layer is written once; a model is a folder with a generated
 * `config.h` (variable table, value references, sizes) and a hand-written
 * `model.c` containing only its equations.  All variables are Float64 and
 * live in the flat array `comp->v`, indexed by value reference
 * (value reference 0 is the independent variable `time`).
 *
 * A model implements the hooks declared at the end of this file.
 */
#ifndef SOFTPCC_MODEL_H
#define SOFTPCC_MODEL_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>
#include <string.h>

/* ---- variable table (filled in by the generated config.h) -------------- */

typedef enum {
    CAUS_INDEPENDENT, CAUS_PARAMETER, CAUS_CALCULATED_PARAMETER,
    CAUS_INPUT, CAUS_OUTPUT, CAUS_LOCAL
} Causality;

typedef enum { VARI_CONSTANT, VARI_FIXED, VARI_TUNABLE, VARI_DISCRETE, VARI_CONTINUOUS } Variability;

/* the variable's FMI type; every value is stored as a double in comp->v (an
 * integer, boolean or enumeration holds a whole number; 0 or 1 for a boolean) */
typedef enum { T_FLOAT64, T_INT32, T_BOOLEAN, T_ENUMERATION } VarType;

typedef struct {
    const char *name;
    VarType type;
    Causality causality;
    Variability variability;
    bool settable;      /* initial="exact" (start value may be set before init) */
    double start;
    double min;         /* -HUGE_VAL if unbounded */
    double max;         /* +HUGE_VAL if unbounded */
} VarInfo;

#include "config.h"     /* MODEL_IDENTIFIER, INSTANTIATION_TOKEN, N_VARS, N_STATES,
                           STATE_VRS, DERIVATIVE_VRS, VARS[] and model-specific VR_* */

#ifndef N_STATES
#define N_STATES 0
#endif
#define N_STATES_ALLOC (N_STATES > 0 ? N_STATES : 1)

/* ---- instance -------------------------------------------------------- */

typedef enum {
    ST_INSTANTIATED   = 1 << 0,
    ST_INIT           = 1 << 1,
    ST_EVENT          = 1 << 2,   /* ME event mode                        */
    ST_CONTINUOUS     = 1 << 3,   /* ME continuous-time mode              */
    ST_STEP           = 1 << 4,   /* CS step complete / step mode         */
    ST_STEP_FAILED    = 1 << 5,   /* CS: doStep returned an error         */
    ST_TERMINATED     = 1 << 6,
    ST_ERROR          = 1 << 7
} ModelState;

#define ST_ANY (ST_INSTANTIATED | ST_INIT | ST_EVENT | ST_CONTINUOUS | ST_STEP | \
                ST_STEP_FAILED | ST_TERMINATED | ST_ERROR)

typedef enum { IF_MODEL_EXCHANGE, IF_CO_SIMULATION } InterfaceType;

typedef enum { ST_OK = 0, ST_WARNING = 1, ST_DISCARD = 2, ST_ERR = 3, ST_FATAL = 4 } Status;

typedef void (*Logger2)(void *env, const char *instanceName, int status,
                        const char *category, const char *message, ...);
typedef void (*Logger3)(void *env, int status, const char *category, const char *message);

typedef struct ModelInstance {
    char *instanceName;
    int fmiVersion;             /* 2 or 3 */
    InterfaceType type;
    Logger2 logger2;
    Logger3 logger3;
    void *env;
    bool loggingOn;
    ModelState state;

    double startTime;
    double stopTime;
    bool stopTimeDefined;
    double tolerance;

    double v[N_VARS];           /* all variables by value reference; v[0] is time */
    bool isDirty;               /* inputs/parameters/states changed since last calculateValues */

    /* event information (sampled models) */
    bool nextEventTimeDefined;
    double nextEventTime;
    bool valuesOfContinuousStatesChanged;
    bool terminateSimulation;

    /* statistics */
    uint64_t nSteps;            /* internal (sub-)steps taken in co-simulation */

    void *data;                 /* model-specific data (allocated by model_instantiate) */
} ModelInstance;

#define TIME (comp->v[0])

/* Time tolerance for time events [s]: events closer than this are "now". */
#define EVENT_EPS 1e-9

/* Bounded work per call, so that an FMU never hangs its importer: a
 * co-simulation step (or a model-exchange event update) that would need more
 * internal integrator sub-steps or more sample events than these is refused
 * with fmi2Error/fmi3Error and a logged reason, before any work is done.
 * 1e5 sub-steps of the largest plant take about 10 s; 1e6 samples of a
 * sampled component well below 1 s. */
#define MAX_SUBSTEPS_PER_STEP 100000.0
#define MAX_EVENTS_PER_STEP 1000000.0
/* Sample instants t0 + k/rate must stay resolvable in double precision: the
 * spacing of doubles at the current time may be at most this fraction of the
 * sample period (at 1 kHz: |t| < 4.3e9 s).  Beyond, t0 + k/rate would round
 * back onto earlier instants and an event loop would never advance. */
#define TIME_RESOLUTION 1e-3

/* ---- shared helpers (common.c) ------------------------------------------ */

ModelInstance *createInstance(int fmiVersion, InterfaceType type, const char *instanceName,
                              const char *token, Logger2 l2, Logger3 l3, void *env,
                              bool loggingOn);
void freeInstance(ModelInstance *comp);
Status resetInstance(ModelInstance *comp);
void setStartValues(ModelInstance *comp);
void logError(ModelInstance *comp, const char *fmt, ...);
void logEvent(ModelInstance *comp, const char *fmt, ...);
void logEvaluation(ModelInstance *comp, const char *what);
bool invalidState(ModelInstance *comp, const char *f, int allowed);
const char *stateName(ModelInstance *comp);
Status getFloat64(ModelInstance *comp, const unsigned vr[], size_t nvr, double value[]);
Status setFloat64(ModelInstance *comp, const unsigned vr[], size_t nvr, const double value[]);
/* the same for variables of type `type` (values as doubles), called by the typed
 * getters and setters of fmi2Functions.c / fmi3Functions.c named `f` */
Status getValues(ModelInstance *comp, const char *f, VarType type, const unsigned vr[],
                 size_t nvr, double value[]);
Status setValues(ModelInstance *comp, const char *f, VarType type, const unsigned vr[],
                 size_t nvr, const double value[]);
Status enterInitialization(ModelInstance *comp, double startTime, bool stopTimeDefined,
                           double stopTime);
Status exitInitialization(ModelInstance *comp);
Status updateIfDirty(ModelInstance *comp);
Status eventUpdate(ModelInstance *comp);
Status getContinuousStates(ModelInstance *comp, double x[], size_t nx);
Status setContinuousStates(ModelInstance *comp, const double x[], size_t nx);
Status getDerivatives(ModelInstance *comp, double dx[], size_t nx);
Status setTime(ModelInstance *comp, double t);
bool requireModelExchange(ModelInstance *comp, const char *f);
Status checkTimeResolution(ModelInstance *comp, const char *who, double rate, double t);
Status checkEventCount(ModelInstance *comp, const char *who, double nEvents);

/* shared co-simulation driver (cosimulation.c) */
Status doStep(ModelInstance *comp, double currentCommunicationPoint, double h);

/* FMU state (fmi2GetFMUstate / fmi3GetFMUState, their serialisation): a
 * snapshot is the instance's variables, mode and event data followed by the
 * model's own part (model_saveState), all as plain bytes -- the in-memory
 * FMUstate and its serialisation are the same bytes, so a state serialised by
 * one instance restores into another of the same FMU (checked by its token). */
Status getState(ModelInstance *comp, void **state);
Status setState(ModelInstance *comp, const void *state);
Status freeState(ModelInstance *comp, void **state);
Status serializedStateSize(ModelInstance *comp, const void *state, size_t *size);
Status serializeState(ModelInstance *comp, const void *state, unsigned char bytes[], size_t size);
Status deserializeState(ModelInstance *comp, const unsigned char bytes[], size_t size,
                        void **state);

/* a model writes its part through a StateWriter (which only counts while its
 * buffer is NULL) and reads it back through a StateReader, which refuses to
 * read past the end (ok becomes false) */
typedef struct { unsigned char *buf; size_t pos; } StateWriter;
typedef struct { const unsigned char *buf; size_t pos, n; bool ok; } StateReader;

static inline void putBytes(StateWriter *w, const void *src, size_t n) {
    if (w->buf && n) memcpy(w->buf + w->pos, src, n);
    w->pos += n;
}
static inline bool getBytes(StateReader *r, void *dst, size_t n) {
    if (!r->ok || r->n - r->pos < n) { r->ok = false; return false; }
    if (n) memcpy(dst, r->buf + r->pos, n);
    r->pos += n;
    return true;
}

/* small numeric helpers */
static inline double clampd(double x, double lo, double hi) {
    return x < lo ? lo : (x > hi ? hi : x);
}

/* ---- hooks every model implements (model.c) ------------------------------ */

/* Allocate model data (comp->data); called at instantiation and reset. */
Status model_instantiate(ModelInstance *comp);
/* Free comp->data. */
void model_free(ModelInstance *comp);
/* Called in initialization mode (possibly several times) and at
 * exitInitializationMode: check parameters, set internal (discrete) states,
 * outputs at the start time and the first time event. */
Status model_initialize(ModelInstance *comp);
/* Continuous-time equations: derivatives and outputs from states, inputs and
 * parameters (called whenever the FMU is "dirty"). */
Status model_calculateValues(ModelInstance *comp);
/* Time event at TIME: process every sample due now, set comp->nextEventTime. */
Status model_eventUpdate(ModelInstance *comp);
/* Co-simulation hook: advance the continuous part by h (no event inside
 * (TIME, TIME+h)); on success TIME is advanced by the caller. */
Status model_advance(ModelInstance *comp, double h);
/* Called by the getters after updateIfDirty, with the value references about
 * to be read: a model that computes some variables lazily (the plant's
 * derivatives in co-simulation) computes them here. */
Status model_prepareGet(ModelInstance *comp, const unsigned vr[], size_t nvr);
/* Co-simulation hook, called before a step [TIME, TIME+h] changes anything:
 * refuse (log and return ST_ERR) a step whose work would exceed
 * MAX_SUBSTEPS_PER_STEP / MAX_EVENTS_PER_STEP or the time resolution. */
Status model_checkStep(ModelInstance *comp, double h);
#ifdef PROVIDES_DIRECTIONAL_DERIVATIVES
/* Partial derivatives at the current point (fmi*GetDirectionalDerivative):
 * sens[i] = sum_j d unknown[i] / d known[j] * seed[j]; adjoint = 0 gives the
 * forward product, adjoint = 1 the adjoint one (fmi3GetAdjointDerivative:
 * sens[j] = sum_i seed[i] * d unknown[i] / d known[j], seeds on the unknowns).
 * Unknowns and knowns the model cannot differentiate are refused (logged). */
Status model_directionalDerivative(ModelInstance *comp, const char *f, bool adjoint,
                                   const unsigned unknowns[], size_t nUnknowns,
                                   const unsigned knowns[], size_t nKnowns,
                                   const double seed[], double sens[]);
/* The components' directional derivatives from their partial derivatives one at a
 * time (common.c): partial(comp, unknown, known, &d) sets d = d unknown / d known at
 * the current point, or logs (naming f) and returns ST_ERR for a pair it does not
 * differentiate; the product (forward or adjoint) is then formed here, after the
 * arguments are checked (NULL, non-finite seeds). */
typedef Status (*PartialFn)(ModelInstance *comp, const char *f, unsigned unknown,
                            unsigned known, double *d);
Status productOfPartials(ModelInstance *comp, const char *f, bool adjoint,
                         const unsigned unknowns[], size_t nUnknowns,
                         const unsigned knowns[], size_t nKnowns,
                         const double seed[], double sens[], PartialFn partial);
/* the refusal of an unknown or known a model's partial does not differentiate */
Status refuseDerivative(ModelInstance *comp, const char *f, unsigned vr, const char *what);
#endif
/* FMU state: write the model's data that a snapshot must restore (not what is
 * recomputed from comp->v or loaded at instantiation) through w; called once
 * to count (w->buf NULL) and once to write. */
void model_saveState(ModelInstance *comp, StateWriter *w);
/* Read back what model_saveState wrote; validate everything before changing
 * the instance, and return ST_ERR (logged) for data that does not fit. */
Status model_restoreState(ModelInstance *comp, StateReader *r);

#endif
