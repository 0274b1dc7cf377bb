/* The substep loop of `cranebench.physics.CranePhysics.time_step`, in C.

   A 20 ms time step moves each servo's target toward the commanded speed by at most its rate,
   then runs `substeps` calls of MuJoCo's `mj_step`; after each one the env meters each motor's
   power `f * v` and checks every motor against its flow limit, and at the end adds the time step's
   positive work. Between physics steps that bookkeeping cost Python about a quarter of an env step.

   The loop does exactly what the Python loop does, in the same IEEE operations (numpy's maximum
   and minimum, one product per motor, the substeps' energies summed in order; no fused
   multiply-add, `setup.py`), so both give the same trajectories bit for bit; the tests compare them.
   It stops after the first substep that leaves a motor over its flow limit and returns that
   substep's index: slowing the motor (`CranePhysics._limit_speed`) stays in Python, and the caller
   resumes the loop at the next substep.

   `mj_step` is called through the address of the function in the MuJoCo library the Python
   bindings have loaded (found with ctypes), and the model, data and arrays through the addresses
   of the bindings' own buffers, which never move and which the loop's handle keeps alive; so this
   file includes no MuJoCo header and depends on no MuJoCo version beyond `mj_step`'s signature.
   One difference remains: a fatal MuJoCo error inside `mj_step` (`mju_error`, not a warning) ends
   the process here, where the bindings' call raises `mujoco.FatalError`. Built where a C compiler
   is found (`setup.py`, optional); without it the env runs the Python loop, with the same results. */

#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stdint.h>
#include <stdlib.h>

#define MOTORS 6
#define CAPSULE "cranebench._substeps.Loop"

typedef void (*mj_step_fn)(const void *model, void *data);

typedef struct {
    mj_step_fn step;
    const void *model;
    void *data;
    const double *force;    /* mjData.actuator_force (MOTORS) */
    const double *velocity; /* mjData.actuator_velocity (MOTORS) */
    const double *qvel;     /* mjData.qvel */
    double *ctrl;           /* mjData.ctrl (MOTORS) */
    double *u;              /* the rate-limited targets sent to the servos, q1..q6 */
    const double *target;   /* the time step's target speeds, q1..q6 */
    double *work;           /* each actuator's positive work so far */
    Py_ssize_t substeps;
    double dt;
    Py_ssize_t act_ids[MOTORS]; /* the actuator id of q1..q6 */
    Py_ssize_t dofs[MOTORS];    /* the qvel index of q1..q6 */
    double over[MOTORS];        /* q_i is over its flow limit when its speed is > over[i] ... */
    double under[MOTORS];       /* ... or < under[i] */
    double rate[MOTORS];        /* the most a target sent to a servo moves per time step */
    double power[];             /* substeps x MOTORS: f * v after each substep */
} Loop;

/* numpy's maximum and minimum for NaN (propagated); on a tie of +0 and -0 numpy may return the
   other zero, which changes nothing here: a tie in the rate limit needs a rate of 0, and the sign of
   a zero energy vanishes when it is added to the work, which starts at +0. */
static inline double np_max(double a, double b) { return (a >= b || a != a) ? a : b; }
static inline double np_min(double a, double b) { return (a <= b || a != a) ? a : b; }

static void *address(PyObject *value) {
    void *p = PyLong_AsVoidPtr(value);
    if (p == NULL && !PyErr_Occurred())
        PyErr_SetString(PyExc_ValueError, "a null address");
    return p;
}

static int numbers(PyObject *seq, int integers, Py_ssize_t *ints, double *floats) {
    PyObject *fast = PySequence_Fast(seq, "act_ids, dofs, over, under and rate must be sequences");
    if (fast == NULL)
        return -1;
    if (PySequence_Fast_GET_SIZE(fast) != MOTORS) {
        PyErr_Format(PyExc_ValueError, "act_ids, dofs, over, under and rate need %d values each", MOTORS);
        Py_DECREF(fast);
        return -1;
    }
    for (int i = 0; i < MOTORS; i++) {
        PyObject *item = PySequence_Fast_GET_ITEM(fast, i);
        if (integers)
            ints[i] = PyNumber_AsSsize_t(item, PyExc_OverflowError);
        else
            floats[i] = PyFloat_AsDouble(item);
        if (PyErr_Occurred()) {
            Py_DECREF(fast);
            return -1;
        }
    }
    Py_DECREF(fast);
    return 0;
}

static void loop_free(PyObject *capsule) {
    Py_XDECREF((PyObject *)PyCapsule_GetContext(capsule));
    free(PyCapsule_GetPointer(capsule, CAPSULE));
}

/* loop(owners, step, model, data, force, velocity, qvel, ctrl, u, target, work, nu, nv, substeps,
        dt, act_ids, dofs, over, under, rate) -> a capsule.
   `owners` (any object: the model, the data and the arrays) is kept alive with the capsule; then
   ten addresses (ints) of the function and of the arrays (float64: nu values, qvel nv, the rest
   MOTORS); the last five sequences of MOTORS numbers. */
static PyObject *make_loop(PyObject *self, PyObject *args) {
    PyObject *owners, *a[10], *seqs[5];
    Py_ssize_t nu, nv, substeps;
    double dt;
    if (!PyArg_ParseTuple(args, "OOOOOOOOOOOnnndOOOOO", &owners, &a[0], &a[1], &a[2], &a[3], &a[4], &a[5], &a[6],
                          &a[7], &a[8], &a[9], &nu, &nv, &substeps, &dt, &seqs[0], &seqs[1], &seqs[2], &seqs[3],
                          &seqs[4]))
        return NULL;
    if (nu != MOTORS) {
        PyErr_Format(PyExc_ValueError, "the loop meters %d actuators, the model has %zd", MOTORS, nu);
        return NULL;
    }
    void *p[10];
    for (int i = 0; i < 10; i++)
        if ((p[i] = address(a[i])) == NULL)
            return NULL;
    if (substeps < 1 || substeps > 1000) {
        PyErr_SetString(PyExc_ValueError, "substeps must be 1 to 1000");
        return NULL;
    }
    Loop *loop = malloc(sizeof(Loop) + sizeof(double) * substeps * MOTORS);
    if (loop == NULL)
        return PyErr_NoMemory();
    loop->step = (mj_step_fn)p[0];
    loop->model = p[1];
    loop->data = p[2];
    loop->force = p[3];
    loop->velocity = p[4];
    loop->qvel = p[5];
    loop->ctrl = p[6];
    loop->u = p[7];
    loop->target = p[8];
    loop->work = p[9];
    loop->substeps = substeps;
    loop->dt = dt;
    if (numbers(seqs[0], 1, loop->act_ids, NULL) || numbers(seqs[1], 1, loop->dofs, NULL) ||
        numbers(seqs[2], 0, NULL, loop->over) || numbers(seqs[3], 0, NULL, loop->under) ||
        numbers(seqs[4], 0, NULL, loop->rate)) {
        free(loop);
        return NULL;
    }
    for (int i = 0; i < MOTORS; i++) {
        if (loop->act_ids[i] < 0 || loop->act_ids[i] >= nu || loop->dofs[i] < 0 || loop->dofs[i] >= nv) {
            PyErr_SetString(PyExc_ValueError, "act_ids must be actuators (0 to nu - 1) and dofs dofs (0 to nv - 1)");
            free(loop);
            return NULL;
        }
    }
    PyObject *capsule = PyCapsule_New(loop, CAPSULE, loop_free);
    if (capsule == NULL) {
        free(loop);
        return NULL;
    }
    Py_INCREF(owners);
    if (PyCapsule_SetContext(capsule, owners)) {
        Py_DECREF(owners);
        Py_DECREF(capsule);
        return NULL;
    }
    return capsule;
}

/* run(loop, first) -> k. From substep 0 (first == 0): move each target sent to a servo toward the
   time step's target by at most its rate and send it; then substeps first..substeps-1, each
   metered (f * v) and checked against the flow limits. Returns the first substep after which a
   motor is over its flow limit, for the caller to slow it and resume at k + 1; or, the time step
   done, `substeps`, its positive work added to `work`. */
static PyObject *run(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "run(loop, first) takes 2 arguments");
        return NULL;
    }
    Loop *loop = PyCapsule_GetPointer(args[0], CAPSULE);
    if (loop == NULL)
        return NULL;
    Py_ssize_t first = PyLong_AsSsize_t(args[1]);
    if (first == -1 && PyErr_Occurred())
        return NULL;
    const Py_ssize_t n = loop->substeps;
    if (first < 0 || first > n) {
        PyErr_SetString(PyExc_ValueError, "first must be a substep of the time step");
        return NULL;
    }
    const double *force = loop->force, *velocity = loop->velocity, *qvel = loop->qvel;
    Py_ssize_t k = first;
    Py_BEGIN_ALLOW_THREADS
    if (first == 0) {
        for (int i = 0; i < MOTORS; i++) { /* the Python loop's numpy calls, in the same operations */
            double step = loop->target[i] - loop->u[i];
            step = np_min(np_max(step, -loop->rate[i]), loop->rate[i]);
            loop->u[i] += step;
            loop->ctrl[loop->act_ids[i]] = loop->u[i];
        }
    }
    for (; k < n; k++) {
        loop->step(loop->model, loop->data);
        double *row = loop->power + k * MOTORS;
        for (int j = 0; j < MOTORS; j++)
            row[j] = force[j] * velocity[j];
        int over = 0;
        for (int i = 0; i < MOTORS; i++) {
            double v = qvel[loop->dofs[i]];
            if (v > loop->over[i] || v < loop->under[i]) {
                over = 1;
                break;
            }
        }
        if (over)
            break;
    }
    if (k == n) { /* as CranePhysics._add_pending_work: max(f * v, 0) summed over the substeps in
                     order, times the substep, added to the work */
        for (int j = 0; j < MOTORS; j++) {
            double energy = np_max(loop->power[j], 0.0);
            for (Py_ssize_t s = 1; s < n; s++)
                energy += np_max(loop->power[s * MOTORS + j], 0.0);
            energy *= loop->dt;
            loop->work[j] += energy;
        }
    }
    Py_END_ALLOW_THREADS
    return PyLong_FromSsize_t(k);
}

static PyMethodDef methods[] = {
    {"loop", make_loop, METH_VARARGS,
     "loop(owners, step, model, data, force, velocity, qvel, ctrl, u, target, work, nu, nv, substeps, dt, act_ids, dofs, over, under, rate) -> capsule"},
    {"run", (PyCFunction)(void (*)(void))run, METH_FASTCALL,
     "run(loop, first) -> the first substep that left a motor over its flow limit, or substeps (the time step done)"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_substeps", "The env's substep loop in C.", -1, methods};

#ifndef SOURCE_SHA256
#define SOURCE_SHA256 ""
#endif

PyMODINIT_FUNC PyInit__substeps(void) {
    PyObject *m = PyModule_Create(&module);
    /* the sha256 of this file when it was built (setup.py), for the package to tell a stale build */
    if (m != NULL && PyModule_AddStringConstant(m, "SOURCE_SHA256", SOURCE_SHA256)) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
