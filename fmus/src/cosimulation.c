/*
 * softpcc FMI layer -- the shared co-simulation driver.
 *
 * A communication step [t, t+h] is split at the model's time events.  Between
 * events the model's own integrator (model_advance) advances the continuous
 * part; at each event (including one falling exactly on t+h) the model's
 * discrete update runs with the inputs held over the step.  Invalid
 * arguments leave the instance usable; a failure of the model's integrator
 * or event update puts it into the StepFailed state (reset recovers it).
 */
#include <math.h>

#include "model.h"

static Status advanceTo(ModelInstance *comp, double tEnd);

Status doStep(ModelInstance *comp, double currentCommunicationPoint, double h) {
    if (!isfinite(currentCommunicationPoint) || !isfinite(h)) {
        logError(comp, "doStep: communication point %g and step size %g must be finite.",
                 currentCommunicationPoint, h);
        return ST_ERR;
    }
    /* FMI 3.0 4.2.1: "communicationStepSize must be > 0.0" (also -0.0 and 0) */
    if (!(h > 0)) {
        logError(comp, "doStep: communicationStepSize %g must be > 0.", h);
        return ST_ERR;
    }
    if (fabs(currentCommunicationPoint - TIME) > 1e-8 * (1.0 + fabs(TIME))) {
        logError(comp, "doStep: currentCommunicationPoint %.17g differs from the FMU time %.17g.",
                 currentCommunicationPoint, TIME);
        return ST_ERR;
    }
    const double tEnd = currentCommunicationPoint + h;
    if (!(tEnd > TIME)) {
        logError(comp, "doStep: step size %g is below the time resolution at t = %.17g.", h, TIME);
        return ST_ERR;
    }
    /* FMI 2.0 fmi2SetupExperiment / FMI 3.0 fmi3EnterInitializationMode: "if the
     * environment tries to compute past stopTime the FMU has to return Error";
     * a last step that overshoots by rounding of t + h only is accepted */
    if (comp->stopTimeDefined && tEnd > comp->stopTime + 1e-9 * (1.0 + fabs(comp->stopTime))) {
        logError(comp, "doStep: the step to t = %.17g would compute past stopTime %.17g.", tEnd,
                 comp->stopTime);
        return ST_ERR;
    }
    /* refuse a step needing unbounded work before anything changes */
    if (model_checkStep(comp, tEnd - TIME) != ST_OK) return ST_ERR;
    Status s = advanceTo(comp, tEnd);
    if (s != ST_OK) comp->state = ST_STEP_FAILED;
    return s;
}

static Status advanceTo(ModelInstance *comp, double tEnd) {
    Status s = updateIfDirty(comp);
    if (s != ST_OK) return s;

    /* an event due at the start (e.g. inputs changed exactly at a sample instant) */
    if (comp->nextEventTimeDefined && TIME >= comp->nextEventTime - EVENT_EPS) {
        if ((s = model_eventUpdate(comp)) != ST_OK) return s;
    }
    /* backstop for model_checkStep: never loop without bound */
    double nEvents = 0;
    while (TIME < tEnd - EVENT_EPS) {
        if (++nEvents > MAX_EVENTS_PER_STEP + 2)
            return checkEventCount(comp, "doStep", nEvents);
        double tNext = tEnd;
        if (comp->nextEventTimeDefined && comp->nextEventTime < tNext) tNext = comp->nextEventTime;
        if (tNext > TIME) {
            if ((s = model_advance(comp, tNext - TIME)) != ST_OK) return s;
        }
        TIME = tNext;
        if (comp->nextEventTimeDefined && TIME >= comp->nextEventTime - EVENT_EPS) {
            if ((s = model_eventUpdate(comp)) != ST_OK) return s;
        }
    }
    TIME = tEnd;
    comp->isDirty = true;
    if ((s = model_calculateValues(comp)) != ST_OK) return s;
    comp->isDirty = false;
    return ST_OK;
}
