/*
 * softpcc FMI layer -- FMI 2.0 API (model exchange and co-simulation in one
 * binary).  Every entry point checks its arguments and the instance state,
 * logs problems through the importer's logger and returns fmi2Error; it
 * never aborts the importer.
 */
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "model.h"

#include "fmi2Functions.h"

#define C ((ModelInstance *)c)
#define CHECK(name, allowed)                                             \
    if (!c) return fmi2Error;                                            \
    if (invalidState(C, name, allowed)) return fmi2Error;
#define RET(s) return (fmi2Status)(s)
/* Model-exchange functions (FMI 2.0 3.2) are not part of the co-simulation
 * state machine: reject them on a co-simulation instance */
#define CHECK_ME(name, allowed)                                          \
    CHECK(name, allowed)                                                 \
    if (!requireModelExchange(C, name)) return fmi2Error;

static fmi2Status notSupported(fmi2Component c, const char *f) {
    if (c) logError(C, "%s is not supported by this FMU.", f);
    return fmi2Error;
}

/* ---- common functions ---------------------------------------------------- */

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories,
                               const fmi2String categories[]) {
    CHECK("fmi2SetDebugLogging", ST_ANY);
    (void)nCategories; (void)categories;
    C->loggingOn = loggingOn ? true : false;
    return fmi2OK;
}

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation,
                              const fmi2CallbackFunctions *functions, fmi2Boolean visible,
                              fmi2Boolean loggingOn) {
    (void)fmuResourceLocation; (void)visible;
    if (!functions || !functions->logger) return NULL;
    if (fmuType != fmi2ModelExchange && fmuType != fmi2CoSimulation) {
        functions->logger(functions->componentEnvironment, instanceName, fmi2Error,
                          "logStatusError", "fmi2Instantiate: unknown fmuType.");
        return NULL;
    }
    return createInstance(2, fmuType == fmi2CoSimulation ? IF_CO_SIMULATION : IF_MODEL_EXCHANGE,
                          instanceName, fmuGUID, (Logger2)functions->logger, NULL,
                          functions->componentEnvironment, loggingOn ? true : false);
}

void fmi2FreeInstance(fmi2Component c) {
    freeInstance(C);
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined,
                               fmi2Real tolerance, fmi2Real startTime,
                               fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
    CHECK("fmi2SetupExperiment", ST_INSTANTIATED);
    if (!isfinite(startTime) || (stopTimeDefined && !(stopTime >= startTime))) {
        logError(C, "fmi2SetupExperiment: invalid start/stop time %g/%g.", startTime, stopTime);
        return fmi2Error;
    }
    C->tolerance = toleranceDefined ? tolerance : 0.0;
    C->startTime = startTime;
    C->stopTimeDefined = stopTimeDefined ? true : false;
    C->stopTime = stopTime;
    C->v[0] = startTime;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    CHECK("fmi2EnterInitializationMode", ST_INSTANTIATED);
    RET(enterInitialization(C, C->startTime, C->stopTimeDefined, C->stopTime));
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    CHECK("fmi2ExitInitializationMode", ST_INIT);
    RET(exitInitialization(C));
}

fmi2Status fmi2Terminate(fmi2Component c) {
    CHECK("fmi2Terminate", ST_EVENT | ST_CONTINUOUS | ST_STEP | ST_STEP_FAILED);
    C->state = ST_TERMINATED;
    return fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component c) {
    CHECK("fmi2Reset", ST_ANY);
    RET(resetInstance(C));
}

#define GETSET_ALLOWED (ST_INSTANTIATED | ST_INIT | ST_EVENT | ST_CONTINUOUS | ST_STEP | \
                        ST_STEP_FAILED | ST_TERMINATED | ST_ERROR)

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                       fmi2Real value[]) {
    CHECK("fmi2GetReal", GETSET_ALLOWED);
    RET(getFloat64(C, vr, nvr, value));
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                       const fmi2Real value[]) {
    CHECK("fmi2SetReal", ST_INSTANTIATED | ST_INIT | ST_EVENT | ST_CONTINUOUS | ST_STEP);
    RET(setFloat64(C, vr, nvr, value));
}

/* Integer (and enumeration) and Boolean variables, stored as doubles */
static fmi2Status getTyped(fmi2Component c, const char *f, VarType t, const fmi2ValueReference vr[],
                           size_t nvr, fmi2Integer *ival, fmi2Boolean *bval) {
    CHECK(f, GETSET_ALLOWED);
    if (nvr == 0) return fmi2OK;
    if (!vr || (!ival && !bval)) { logError(C, "%s: NULL argument.", f); return fmi2Error; }
    double *tmp = (double *)malloc(nvr * sizeof(double));
    if (!tmp) { logError(C, "%s: out of memory.", f); return fmi2Error; }
    Status s = getValues(C, f, t, vr, nvr, tmp);
    for (size_t i = 0; s == ST_OK && i < nvr; i++) {
        if (ival) ival[i] = (fmi2Integer)tmp[i];
        else bval[i] = tmp[i] != 0.0 ? fmi2True : fmi2False;
    }
    free(tmp);
    RET(s);
}

static fmi2Status setTyped(fmi2Component c, const char *f, VarType t, const fmi2ValueReference vr[],
                           size_t nvr, const fmi2Integer *ival, const fmi2Boolean *bval) {
    CHECK(f, ST_INSTANTIATED | ST_INIT | ST_EVENT | ST_CONTINUOUS | ST_STEP);
    if (nvr == 0) return fmi2OK;
    if (!vr || (!ival && !bval)) { logError(C, "%s: NULL argument.", f); return fmi2Error; }
    double *tmp = (double *)malloc(nvr * sizeof(double));
    if (!tmp) { logError(C, "%s: out of memory.", f); return fmi2Error; }
    for (size_t i = 0; i < nvr; i++) tmp[i] = ival ? (double)ival[i] : (bval[i] ? 1.0 : 0.0);
    Status s = setValues(C, f, t, vr, nvr, tmp);
    free(tmp);
    RET(s);
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          fmi2Integer value[]) {
    return getTyped(c, "fmi2GetInteger", T_INT32, vr, nvr, value, NULL);
}
fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          fmi2Boolean value[]) {
    return getTyped(c, "fmi2GetBoolean", T_BOOLEAN, vr, nvr, NULL, value);
}
fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          const fmi2Integer value[]) {
    return setTyped(c, "fmi2SetInteger", T_INT32, vr, nvr, value, NULL);
}
fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          const fmi2Boolean value[]) {
    return setTyped(c, "fmi2SetBoolean", T_BOOLEAN, vr, nvr, NULL, value);
}

/* This FMU has no String variables. */
static fmi2Status noVariables(fmi2Component c, const char *f, size_t nvr) {
    if (!c) return fmi2Error;
    if (nvr == 0) return fmi2OK;
    logError(C, "%s: this FMU has no variables of this type (unknown value reference).", f);
    return fmi2Error;
}

fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                         fmi2String value[]) {
    (void)vr; (void)value; return noVariables(c, "fmi2GetString", nvr);
}
fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                         const fmi2String value[]) {
    (void)vr; (void)value; return noVariables(c, "fmi2SetString", nvr);
}

/* FMU state (FMI 2.0 2.1.8): a snapshot of the whole instance (common.c) */
fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *s) {
    CHECK("fmi2GetFMUstate", ST_ANY);
    RET(getState(C, (void **)s));
}
fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate s) {
    CHECK("fmi2SetFMUstate", ST_ANY);
    RET(setState(C, s));
}
fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *s) {
    CHECK("fmi2FreeFMUstate", ST_ANY);
    RET(freeState(C, (void **)s));
}
fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate s, size_t *n) {
    CHECK("fmi2SerializedFMUstateSize", ST_ANY);
    RET(serializedStateSize(C, s, n));
}
fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate s, fmi2Byte b[], size_t n) {
    CHECK("fmi2SerializeFMUstate", ST_ANY);
    RET(serializeState(C, s, (unsigned char *)b, n));
}
fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte b[], size_t n,
                                   fmi2FMUstate *s) {
    CHECK("fmi2DeSerializeFMUstate", ST_ANY);
    RET(deserializeState(C, (const unsigned char *)b, n, (void **)s));
}
/* FMI 2.0 2.1.9: dz = J dv for the unknowns z (outputs, derivatives) w.r.t. the
 * knowns v (states, inputs, parameters), by the model (model_directionalDerivative) */
fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference z[],
                                        size_t nz, const fmi2ValueReference v[], size_t nv,
                                        const fmi2Real dv[], fmi2Real dz[]) {
#ifdef PROVIDES_DIRECTIONAL_DERIVATIVES
    CHECK("fmi2GetDirectionalDerivative", ST_INIT | ST_EVENT | ST_CONTINUOUS | ST_STEP |
          ST_STEP_FAILED | ST_TERMINATED);
    RET(model_directionalDerivative(C, "fmi2GetDirectionalDerivative", false, z, nz, v, nv,
                                    dv, dz));
#else
    (void)z; (void)nz; (void)v; (void)nv; (void)dv; (void)dz;
    return notSupported(c, "fmi2GetDirectionalDerivative");
#endif
}

/* ---- model exchange ------------------------------------------------------ */

fmi2Status fmi2EnterEventMode(fmi2Component c) {
    CHECK_ME("fmi2EnterEventMode", ST_EVENT | ST_CONTINUOUS);
    C->state = ST_EVENT;
    return fmi2OK;
}

fmi2Status fmi2NewDiscreteStates(fmi2Component c, fmi2EventInfo *info) {
    CHECK_ME("fmi2NewDiscreteStates", ST_EVENT);
    if (!info) { logError(C, "fmi2NewDiscreteStates: eventInfo is NULL."); return fmi2Error; }
    Status s = eventUpdate(C);
    info->newDiscreteStatesNeeded = fmi2False;
    info->terminateSimulation = C->terminateSimulation ? fmi2True : fmi2False;
    info->nominalsOfContinuousStatesChanged = fmi2False;
    info->valuesOfContinuousStatesChanged = C->valuesOfContinuousStatesChanged ? fmi2True : fmi2False;
    info->nextEventTimeDefined = C->nextEventTimeDefined ? fmi2True : fmi2False;
    info->nextEventTime = C->nextEventTime;
    RET(s);
}

fmi2Status fmi2EnterContinuousTimeMode(fmi2Component c) {
    CHECK_ME("fmi2EnterContinuousTimeMode", ST_EVENT);
    C->state = ST_CONTINUOUS;
    return fmi2OK;
}

fmi2Status fmi2CompletedIntegratorStep(fmi2Component c, fmi2Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi2Boolean *enterEventMode, fmi2Boolean *terminateSimulation) {
    CHECK_ME("fmi2CompletedIntegratorStep", ST_CONTINUOUS);
    (void)noSetFMUStatePriorToCurrentPoint;
    if (!enterEventMode || !terminateSimulation) {
        logError(C, "fmi2CompletedIntegratorStep: NULL argument.");
        return fmi2Error;
    }
    *enterEventMode = fmi2False;
    *terminateSimulation = fmi2False;
    return fmi2OK;
}

fmi2Status fmi2SetTime(fmi2Component c, fmi2Real time) {
    CHECK_ME("fmi2SetTime", ST_EVENT | ST_CONTINUOUS);
    RET(setTime(C, time));
}

fmi2Status fmi2SetContinuousStates(fmi2Component c, const fmi2Real x[], size_t nx) {
    CHECK_ME("fmi2SetContinuousStates", ST_CONTINUOUS | ST_EVENT);
    RET(setContinuousStates(C, x, nx));
}

fmi2Status fmi2GetDerivatives(fmi2Component c, fmi2Real derivatives[], size_t nx) {
    CHECK_ME("fmi2GetDerivatives", ST_INIT | ST_EVENT | ST_CONTINUOUS | ST_TERMINATED | ST_ERROR);
    RET(getDerivatives(C, derivatives, nx));
}

fmi2Status fmi2GetEventIndicators(fmi2Component c, fmi2Real eventIndicators[], size_t ni) {
    CHECK_ME("fmi2GetEventIndicators", ST_INIT | ST_EVENT | ST_CONTINUOUS | ST_TERMINATED | ST_ERROR);
    (void)eventIndicators;
    if (ni != 0) {
        logError(C, "fmi2GetEventIndicators: ni = %zu, this FMU has no event indicators.", ni);
        return fmi2Error;
    }
    return fmi2OK;
}

fmi2Status fmi2GetContinuousStates(fmi2Component c, fmi2Real x[], size_t nx) {
    CHECK_ME("fmi2GetContinuousStates", ST_INIT | ST_EVENT | ST_CONTINUOUS | ST_TERMINATED | ST_ERROR);
    RET(getContinuousStates(C, x, nx));
}

fmi2Status fmi2GetNominalsOfContinuousStates(fmi2Component c, fmi2Real x_nominal[], size_t nx) {
    CHECK_ME("fmi2GetNominalsOfContinuousStates", ST_ANY);
    if (nx != N_STATES || (nx > 0 && !x_nominal)) {
        logError(C, "fmi2GetNominalsOfContinuousStates: nx = %zu, expected %d.", nx, (int)N_STATES);
        return fmi2Error;
    }
    for (size_t i = 0; i < nx; i++) x_nominal[i] = STATE_NOMINALS[i];
    return fmi2OK;
}

/* ---- co-simulation ------------------------------------------------------- */

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[]) {
    (void)vr; (void)nvr; (void)order; (void)value;
    return notSupported(c, "fmi2SetRealInputDerivatives");
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                        const fmi2Integer order[], fmi2Real value[]) {
    (void)vr; (void)nvr; (void)order; (void)value;
    return notSupported(c, "fmi2GetRealOutputDerivatives");
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint,
                      fmi2Real communicationStepSize, fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    CHECK("fmi2DoStep", ST_STEP);
    (void)noSetFMUStatePriorToCurrentPoint;
    if (C->type != IF_CO_SIMULATION) {
        logError(C, "fmi2DoStep: instance was not instantiated for co-simulation.");
        return fmi2Error;
    }
    Status s = doStep(C, currentCommunicationPoint, communicationStepSize);
    RET(s);
}

fmi2Status fmi2CancelStep(fmi2Component c) {
    return notSupported(c, "fmi2CancelStep");
}

static fmi2Status statusQuery(fmi2Component c, const char *f) {
    if (!c) return fmi2Error;
    logError(C, "%s: no asynchronous step in progress.", f);
    return fmi2Discard;
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value) {
    (void)s; (void)value; return statusQuery(c, "fmi2GetStatus");
}
fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value) {
    if (c && s == fmi2LastSuccessfulTime && value) { *value = C->v[0]; return fmi2OK; }
    return statusQuery(c, "fmi2GetRealStatus");
}
fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value) {
    (void)s; (void)value; return statusQuery(c, "fmi2GetIntegerStatus");
}
fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value) {
    if (c && s == fmi2Terminated && value) { *value = fmi2False; return fmi2OK; }
    return statusQuery(c, "fmi2GetBooleanStatus");
}
fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value) {
    (void)s; (void)value; return statusQuery(c, "fmi2GetStringStatus");
}
