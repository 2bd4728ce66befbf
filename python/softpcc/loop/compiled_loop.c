/*
 * softpcc: the closed loop's communication steps in C (softpcc.loop.compiled).
 *
 * The same steps, in the same order and with the same floating-point
 * operations, as the Python master's hot loop (softpcc.loop.master._run_loop),
 * on the same buffers: the FMUs' value-reference and value arrays, the
 * compiled estimator + law (a CasADi function, called through its pointer),
 * the per-step frame and the preallocated record.  The FMI functions are the
 * already loaded FMUs' own, passed in as pointers; nothing here knows the
 * plant.  Compiled without contraction (-ffp-contract=off) so that every
 * product and sum rounds as in the Python loop: results equal bit for bit.
 */
#include <stdbool.h>
#include <stddef.h>
#include <string.h>
#include <time.h>

typedef int (*casadi_fn)(const double **arg, double **res, long long *iw, double *w, int mem);
typedef int (*f2_getset)(void *c, const unsigned *vr, size_t nvr, double *value);
typedef int (*f2_step)(void *c, double t, double h, int no_set_prior);
typedef int (*f3_getset)(void *c, const unsigned *vr, size_t nvr, double *value, size_t nvalues);
typedef int (*f2_getbool)(void *c, const unsigned *vr, size_t nvr, int *value);
typedef int (*f3_getbool)(void *c, const unsigned *vr, size_t nvr, bool *value, size_t nvalues);
typedef int (*f3_step)(void *c, double t, double h, bool no_set_prior, bool *event_needed,
                       bool *terminate, bool *early_return, double *last_time);

enum { PLANT, REG, IMU, CAM };
enum { ERR_NONE, ERR_GET, ERR_SET, ERR_STEP, ERR_IMU, ERR_CAM, ERR_LAW };

/* profile slots (seconds, summed over the steps run) */
enum {
    P_GET_PLANT, P_GET_REG, P_GET_IMU, P_GET_CAM, P_INPUTS, P_LAW, P_RECORD,
    P_SET_REG, P_SET_PLANT, P_STEP_PLANT, P_STEP_REG, P_SET_IMU, P_STEP_IMU,
    P_SET_CAM, P_STEP_CAM, P_ROUTE, N_PROFILE
};

typedef struct {
    void *inst;
    void *get, *set, *step;  /* fmi2GetReal/SetReal/DoStep or fmi3GetFloat64/SetFloat64/DoStep */
    long long version;       /* 2 or 3 */
} Fmu;

typedef struct {
    const unsigned *vr;
    long long n;
    double *v;
} Sig;

typedef struct {
    Fmu fmu[4];              /* plant, regulator, IMU, camera */
    Sig rd[4];               /* what each one's outputs are read into (the frame) */
    Sig wr[4];               /* what each one's inputs are written from */
    void *law;               /* the loop step: estimator + law */
    const double **arg;
    double **res;
    long long *iw;
    double *w;
    double *in_x, *in_markers, *in_visible, *in_rpy, *in_new_cam, *in_new_imu, *in_dt;
    double *in_q_true, *in_qd_true, *in_ref;
    const double *x_next, *u;
    long long nx, n_end, nq, nref, nu;
    const double *ref_rows;  /* K x nref, row-major */
    const unsigned char *imu_new, *cam_new, *imu_due, *cam_due;
    const double *frame;
    long long nframe;
    double *rec;             /* K x nframe, row-major */
    long long o_R, o_w, o_end;
    long long use_true, K, profile;
    double gain, h;
    /* carried from one block to the next */
    double t_imu, t_cam;
    long long read_imu, read_cam, k_done;
    /* a failure: what, at which step, the statuses of the calls checked together */
    long long err, err_k;
    long long status[4];
    double times[N_PROFILE];
    long long calls_imu, calls_cam;
    /* the camera's Boolean visibility flags: its fmi2GetBoolean (fmi2Boolean = int) or
     * fmi3GetBoolean (bool) into vis_raw, then 0.0 / 1.0 into cam_vis.v (the frame) */
    void *get_bool;
    Sig cam_vis;
    void *vis_raw;
} Loop;

static inline double now(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

static inline int fmu_get(const Fmu *f, const Sig *s) {
    if (f->version == 2) return ((f2_getset)f->get)(f->inst, s->vr, (size_t)s->n, s->v);
    return ((f3_getset)f->get)(f->inst, s->vr, (size_t)s->n, s->v, (size_t)s->n);
}

static inline int cam_get_visible(const Loop *L) {
    const Fmu *f = &L->fmu[CAM];
    const Sig *s = &L->cam_vis;
    int st;
    if (f->version == 2) {
        int *raw = (int *)L->vis_raw;
        st = ((f2_getbool)L->get_bool)(f->inst, s->vr, (size_t)s->n, raw);
        for (long long i = 0; i < s->n; i++) s->v[i] = raw[i] ? 1.0 : 0.0;
    } else {
        bool *raw = (bool *)L->vis_raw;
        st = ((f3_getbool)L->get_bool)(f->inst, s->vr, (size_t)s->n, raw, (size_t)s->n);
        for (long long i = 0; i < s->n; i++) s->v[i] = raw[i] ? 1.0 : 0.0;
    }
    return st;
}

static inline int fmu_set(const Fmu *f, const Sig *s) {
    if (f->version == 2) return ((f2_getset)f->set)(f->inst, s->vr, (size_t)s->n, s->v);
    return ((f3_getset)f->set)(f->inst, s->vr, (size_t)s->n, s->v, (size_t)s->n);
}

static inline int fmu_step(const Fmu *f, double t, double h) {
    if (f->version == 2) return ((f2_step)f->step)(f->inst, t, h, 1);
    bool event = false, terminate = false, early = false;
    double last = 0.0;
    return ((f3_step)f->step)(f->inst, t, h, true, &event, &terminate, &early, &last);
}

static int fail(Loop *L, long long what, long long k, int s0, int s1, int s2, int s3) {
    L->err = what;
    L->err_k = k;
    L->status[0] = s0; L->status[1] = s1; L->status[2] = s2; L->status[3] = s3;
    return (int)what;
}

#define TICK(slot) do { if (prof) { double c_ = now(); L->times[slot] += c_ - c0; c0 = c_; } } while (0)

/* Steps k0 .. k1 - 1 (k1 <= K).  Returns ERR_NONE, or the failure (L->err,
 * L->err_k, L->status); L->k_done counts the recorded steps. */
int spcc_loop_run(Loop *L, long long k0, long long k1) {
    const int prof = (int)L->profile;
    const double h = L->h;
    const Fmu *plant = &L->fmu[PLANT], *reg = &L->fmu[REG], *imu = &L->fmu[IMU], *cam = &L->fmu[CAM];
    const double *y = L->rd[PLANT].v, *p_del = L->rd[REG].v, *ang = L->rd[IMU].v, *cm = L->rd[CAM].v;
    const double *vis = L->cam_vis.v;
    double *reg_v = L->wr[REG].v, *u_v = L->wr[PLANT].v, *imu_v = L->wr[IMU].v, *cam_v = L->wr[CAM].v;
    const long long nu = L->nu, n_end = L->n_end, nq = L->nq;
    casadi_fn law = (casadi_fn)L->law;
    double c0 = prof ? now() : 0.0;
    for (long long k = k0; k < k1; k++) {
        const double t = (double)k * h;
        int s1 = fmu_get(plant, &L->rd[PLANT]);
        TICK(P_GET_PLANT);
        int s2 = fmu_get(reg, &L->rd[REG]);
        TICK(P_GET_REG);
        int s3 = L->read_imu ? fmu_get(imu, &L->rd[IMU]) : 0;
        TICK(P_GET_IMU);
        int s4 = L->read_cam ? fmu_get(cam, &L->rd[CAM]) : 0;
        if (L->read_cam && s4 <= 1) {
            const int s4b = cam_get_visible(L);
            if (s4b > s4) s4 = s4b;
        }
        TICK(P_GET_CAM);
        if (s1 > 1 || s2 > 1 || s3 > 1 || s4 > 1) return fail(L, ERR_GET, k, s1, s2, s3, s4);
        if (L->cam_new[k]) {
            memcpy(L->in_markers, cm, (size_t)(3 * n_end) * sizeof(double));
            memcpy(L->in_visible, vis, (size_t)n_end * sizeof(double));
        }
        L->in_new_cam[0] = L->cam_new[k] ? 1.0 : 0.0;
        if (L->imu_new[k]) memcpy(L->in_rpy, ang, 3 * sizeof(double));
        L->in_new_imu[0] = L->imu_new[k] ? 1.0 : 0.0;
        if (L->use_true) {
            memcpy(L->in_q_true, y, (size_t)nq * sizeof(double));
            memcpy(L->in_qd_true, y + nq, (size_t)nq * sizeof(double));
        }
        memcpy(L->in_ref, L->ref_rows + k * L->nref, (size_t)L->nref * sizeof(double));
        TICK(P_INPUTS);
        if (law(L->arg, L->res, L->iw, L->w, 0)) return fail(L, ERR_LAW, k, 0, 0, 0, 0);
        memcpy(L->in_x, L->x_next, (size_t)L->nx * sizeof(double));
        L->in_dt[0] = h;
        TICK(P_LAW);
        memcpy(L->rec + k * L->nframe, L->frame, (size_t)L->nframe * sizeof(double));
        L->k_done = k + 1;
        TICK(P_RECORD);
        if (k == L->K - 1) break;
        if (L->gain == 1.0) {
            memcpy(reg_v, L->u, (size_t)nu * sizeof(double));
        } else {  /* the actual regulators deliver gain x the command */
            for (long long i = 0; i < nu; i++) reg_v[i] = L->u[i] * L->gain;
        }
        memcpy(u_v, p_del, (size_t)nu * sizeof(double));
        TICK(P_ROUTE);
        s1 = fmu_set(reg, &L->wr[REG]);
        TICK(P_SET_REG);
        s2 = fmu_set(plant, &L->wr[PLANT]);
        TICK(P_SET_PLANT);
        if (s1 > 1 || s2 > 1) return fail(L, ERR_SET, k, s1, s2, 0, 0);
        s1 = fmu_step(plant, t, h);
        TICK(P_STEP_PLANT);
        s2 = fmu_step(reg, t, h);
        TICK(P_STEP_REG);
        if (s1 > 1 || s2 > 1) return fail(L, ERR_STEP, k, s1, s2, 0, 0);
        L->read_imu = L->imu_due[k];
        L->read_cam = L->cam_due[k];
        if (L->read_imu) {
            memcpy(imu_v, y + L->o_R, 9 * sizeof(double));
            memcpy(imu_v + 9, y + L->o_w, 3 * sizeof(double));
            TICK(P_ROUTE);
            s1 = fmu_set(imu, &L->wr[IMU]);
            TICK(P_SET_IMU);
            s2 = fmu_step(imu, L->t_imu, t + h - L->t_imu);
            TICK(P_STEP_IMU);
            L->calls_imu++;
            if (s1 > 1 || s2 > 1) return fail(L, ERR_IMU, k, s1, s2, 0, 0);
            L->t_imu = t + h;
        }
        if (L->read_cam) {
            memcpy(cam_v, y + L->o_end, (size_t)(3 * n_end) * sizeof(double));
            TICK(P_ROUTE);
            s1 = fmu_set(cam, &L->wr[CAM]);
            TICK(P_SET_CAM);
            s2 = fmu_step(cam, L->t_cam, t + h - L->t_cam);
            TICK(P_STEP_CAM);
            L->calls_cam++;
            if (s1 > 1 || s2 > 1) return fail(L, ERR_CAM, k, s1, s2, 0, 0);
            L->t_cam = t + h;
        }
    }
    return ERR_NONE;
}

/* The cost of one clock read (what profiling adds to each slot), over n reads. */
double spcc_loop_clock_cost(long long n) {
    double a = now(), b = a;
    for (long long i = 0; i < n; i++) b = now();
    return (b - a) / (double)(n > 0 ? n : 1);
}
