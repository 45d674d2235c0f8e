/* tplvm.h - v0.10.0 - Gaussian-process latent variable models in one C header
     licence: MIT, see end of file

   Topologically-constrained latent variable models of human motion (Urtasun, Fleet, Geiger,
   Popovic, Darrell, Lawrence, ICML 2008): GP-LVM and GPDM with several activities, the
   locally linear prior and back-constraints that carry topology, their optimiser and linear
   algebra, inference from partial observations, and a runtime model that an engine steps
   every frame.

   USAGE
     #define TPLVM_IMPLEMENTATION     in exactly one .c or .cpp file, before the include
     #include "tplvm.h"
     Every other file includes tplvm.h without the macro. Link with -lm (and -lopenblas when
     TPLVM_USE_OPENBLAS is defined).

   CONTENTS (search for the markers)
     >>types     tplvm_real, tplvm_result, allocator, logger, context
     >>linalg    Cholesky with jitter, triangular solves, log-determinant, SPD inverse, GEMM/SYRK
     >>kernels   RBF, white, bias, linear, sums and element-wise products, gradient contractions
     >>optim     L-BFGS with a strong-Wolfe line search, finite-difference gradient checker
     >>priors    the locally linear prior and topology: LLE weights with Euclidean, phase and
                 transition covariances (Eqs. 4, 6-8), phase estimation (Fourier, key
                 frames), foot-contact detection, transition kernels for back-constraints
                 (Eq. 9) and the transition gate
     >>dynamics  the GPDM prior's description (Eq. 2): sequences, activities, noise floor
     >>models    GP-LVM with dynamics, LL prior, back-constraints: objective (Eqs. 1-3, 5,
                 9), fit, prediction, summary, model files
     >>infer     a fitted model's dynamics: prediction, mixture of activities, simulation;
                 missing-data inference of frames and sequences
     >>motion    skeleton + motion type; BVH read/write (portable for tools), ASF/AMC read,
                 ASF to BVH; motions from channels; forward kinematics and its Jacobian
     >>features  feature vectors (heading-invariant root, unwrapped angles, normalisation)
                 and back to channels; feature-mapping files
     >>animate   MAP animation from sparse joint-position constraints (Eqs. 10-12)
     >>runtime   what an engine loads: immutable runtime model (file), per-character states
                 stepped every frame, pose features, joint channels and world positions
     >>notes     the longer explanations the API's one-line comments point to: LLE
                 regulariser, back-constraints, learnable phase, transition gate, noise floor,
                 mixture weights
     >>impl-*    the implementation, in the same order (binary files and numbers in text in
                 >>impl-types, the text tokenizer in >>impl-motion, rotations in >>impl-rot);
                 no section calls a later one

   FILES
     Runtime models ("TPLVMRT"), models ("TPLVMMD") and feature mappings ("TPLVMFT") share
     one container: little-endian, an 8-byte magic, a u32 version, tagged sections (u32 tag,
     u64 length, body) and a u64 FNV-1a checksum of all bytes before it. Loaders check all of
     it before they allocate, skip sections they do not know and give each failure a code.
     Each format's sections are listed beside its save function. BVH is text (>>motion).

   CONFIG (macro, default, who must see it)
     TPLVM_IMPLEMENTATION    off          the one implementation file
     TPLVM_STATIC            off          every includer: all functions become static
     TPLVM_DEF               extern       every includer: linkage/visibility of the API
     TPLVM_MALLOC(sz,ctx)    malloc(sz)   implementation: define with TPLVM_FREE or neither
     TPLVM_FREE(p,ctx)       free(p)      implementation; ctx is the allocator's user_data
     TPLVM_ASSERT(x)         assert(x)    implementation: programmer errors only
     TPLVM_USE_OPENBLAS      off          implementation: linear algebra through CBLAS/LAPACK
     TPLVM_OPENBLAS_MIN_N    4000         implementation: order from which DEFAULT uses OpenBLAS
     TPLVM_NO_SIMD           off          implementation: never use intrinsics (plain C only)
     TPLVM_NO_STDIO          off          implementation: no file functions (the BVH writer stays)
     TPLVM_NO_STRINGS        off          implementation: tplvm_result_string returns ""
     TPLVM_PTHREADS          off          every includer: tplvm_pthreads_create/_destroy (-pthread)

   CONVENTIONS
     Scalars are double (tplvm_real). Dense matrices are row-major with an explicit leading
     dimension ld >= number of columns, in caller-owned memory, never required to be aligned.
     Data Y is N x D (one frame per row), latent X is N x Q. Kernel hyperparameters are
     positive and stored and optimised as natural logarithms. All objectives are negative log
     posteriors (to be minimised). Functions return tplvm_result: 0 is success, negative values
     are errors (outputs untouched), positive values are non-error outcomes (optimiser stops).
     No global mutable state: distinct objects may be used from distinct threads; one object is
     not to be shared between threads without the caller's lock, except a runtime model, which
     any number of threads step at once, each character with its own tplvm_runtime_state.

   NAMES
     tplvm_<object>_<verb>. Memory and file forms of every format: _load (from a buffer and its
     length) and _load_file (from a path); _save (into a caller's buffer, *size the bytes
     needed) and _save_file (which builds the image in one buffer from the object's context;
     _load_file reads the file whole from ctx; both add TPLVM_ERR_IO). Structs a function
     fills through an out-pointer end in _info;
     structs a caller fills to describe what to make end in _desc. Every enum has a _COUNT after its
     values (tplvm_result, a set of codes, has TPLVM_RESULT_MIN instead).

   CONTEXTS AND ERRORS
     A function takes a context (first argument; NULL for the defaults) when it makes an
     object, or when it allocates or logs without being given an object; a function given an
     object (model, runtime, feature mapping, motion, animation's model) uses the context that
     object was made with. Every error is returned as one code per cause, and logged at
     TPLVM_LOG_ERROR through the context's logger with a message naming the function and the
     argument, field or item index at fault. Functions with no context to hand (kernel
     builders, L-BFGS parameter checks, phase, contacts, transition kernels, logdet) report
     through their result alone.

   QUICK START
     tplvm_gplvm_desc desc;  tplvm_gplvm *model;  tplvm_lbfgs_info rep;
     memset(&desc, 0, sizeof desc);          // zero means default everywhere
     desc.n = N; desc.d = D; desc.q = 2; desc.y = Y; desc.ldy = D;
     if (tplvm_gplvm_create(NULL, &desc, &model) < 0) ...;
     tplvm_gplvm_fit(model, NULL, NULL, NULL, &rep);      // PCA start, then L-BFGS
     tplvm_gplvm_latent(model, X, 2);                      // N x 2 latent positions
     tplvm_gplvm_predict(model, M, Xs, 2, mean, D, var, 0); // poses at new latent points
     tplvm_gplvm_destroy(model);

   HISTORY
     0.11.0 Sparse GPs (tplvm_gplvm_desc.sparse, tplvm_sparse_desc): DTC, FITC and the
            variational bound of Titsias for the pose GP and each activity's dynamics GP, on
            inducing inputs learnt or fixed (tplvm_gplvm_inducing); prediction, inference,
            animation, model files and runtimes take sparse models, and a sparse model's
            runtime steps on its inducing inputs. Model files of sparse models are version 3
            (SPRS); other models still write version 2. Runtime files may describe up to 2^26
            dynamics inputs, not at most n - 1 (a sparse model's can outnumber its pose GP's).
            Codes TPLVM_ERR_INVALID_INDUCING, TPLVM_ERR_SPARSE_KERNEL, TPLVM_ERR_INVALID_JITTER.
            An ARD RBF kernel leaf (TPLVM_KERNEL_RBF_ARD, tplvm_kernel_add_rbf_ard: one inverse
            width per input dimension) wherever kernels go; tplvm_kernel_node gains dims, and
            TPLVM_ERR_KERNEL_DIMS when its dimensions are not its inputs'.
            The names of 0.9.0 that forwarded for one version are gone (TPLVM_NO_DEPRECATED
            with them). Back-constraints by n x s matrices (tplvm_gplvm_desc.bc_cols), O(N s)
            for large N; TPLVM_ERR_INVALID_BC_COLS. More work through the parallel hook, bitwise
            the same for any thread count: triangular solves and the Cholesky's and SPD
            inverse's updates (split by columns or rows), the sparse terms' passes (fixed
            column blocks), the paper's kernel's K(X,X) rows and gradient contraction (fixed
            chunks of rows: its gradient's rounding differs from 0.10.0's).
     0.10.0 One naming rule (NAMES): tplvm_bvh_load, tplvm_asf_load, tplvm_amc_load and
            tplvm_bvh_save for the memory forms, out-structs in _info (tplvm_lbfgs_info,
            tplvm_infer_info, tplvm_animate_info, tplvm_gradient_info, tplvm_parse_info); the
            old names forwarded for one version (gone in 0.11.0). One rule for contexts: makers
            take one, so tplvm_amc_load_file, tplvm_motion_create and tplvm_motion_to_bvh now
            take a context first (before: the source motion's), and tplvm_animate uses its
            model's (before: its own argument). One code per cause: TPLVM_ERR_INVALID_OPTION
            is no longer returned (21 codes from TPLVM_ERR_INVALID_FLAG to
            TPLVM_ERR_STATE_MISMATCH, and TPLVM_ERR_NO_DIMENSION where NULL_ARGUMENT stood);
            every error of a function with a context is logged, naming the item at fault.
            _COUNT on every enum. With TPLVM_USE_OPENBLAS, TPLVM_BACKEND_DEFAULT is the
            built-in code below TPLVM_OPENBLAS_MIN_N (4000) and OpenBLAS from it. The noise
            floor's stiffness carries the balanced weight D/Q (balanced fits held the variance
            at 0.37x the floor; their objective changes, also for 0.9.0 files). The AMC
            frames come from the context given, not the skeleton's; tplvm_phase_fourier
            allocates nothing. A .clang-format, and the header formatted by it. Parallel work
            through the context (tplvm_parallel: the caller's job system runs the tasks;
            TPLVM_PTHREADS gives a pool, tplvm_pthreads_create): the built-in products split by
            rows, bitwise the same results for any number of threads.
     0.9.0  Sequence inference from the best of three starts (tplvm_gplvm_infer_from, its
            objective tplvm_gplvm_infer_objective); a noise floor on learnt dynamics
            (noise_floor, default 1e-3: fits on real motion no longer collapse it);
            L-BFGS max_evaluations; no_centre (GPy) and no_first_prior (GPmat); model files
            version 2 (floor and first-frame flag; version 1 loads) and tplvm_gplvm_file_info
            (the load's memory). Numbers in motion files read and written by the library's own
            code, whatever LC_NUMERIC; the BVH writer without stdio. Data at any scale up to
            |Y| <= 1e300 (TPLVM_ERR_DATA_RANGE beyond); offsets within 1e300; BVH names whole
            and unique (TPLVM_ERR_JOINT_NAME); a repeated position axis refused by the portable
            writer, converted by tplvm_motion_to_bvh; predictions that overflow are
            TPLVM_ERR_NOT_FINITE; the runtime loader within 3 times the file.
     0.8.0  BVH written in the portable form tools import (Blender checked by make
            check-blender), TPLVM_BVH_OWN_CHANNELS for the skeleton's own; ASF to BVH in
            metres or centimetres. Runtime file version 2: start states, feature mapping,
            skeleton, frame time, activity names; the runtime is immutable and characters step
            with states of their own (tplvm_runtime_state_*, tplvm_runtime_advance,
            tplvm_runtime_state_fk); tplvm_runtime_step and _pose take a state. Model files
            (tplvm_gplvm_save / _load) and feature files (tplvm_features_save / _load).
            TPLVM_MAX_LATENT (64) checked wherever models are made.
     0.7.0  transition gate for back-constraints (tplvm_transition_gate), so that transition
            frames of different activities meet in a back-constrained latent space; RBF + WHITE
            kernel matrix and gradient contraction in dedicated, vectorised loops.
     0.6.0  inference and animation evaluate all frames together (blocked solves); the
            learnable phase takes its length (n_phase, TPLVM_ERR_PHASE_LENGTH).
     0.5.0  learnable phase for back-constraints; centred transition covariance (Eq. 6);
            ASF/AMC reader, forward kinematics with Jacobian, ASF to BVH, feature vectors,
            animation from constraints; one motion type (tplvm_motion) for every format.
     0.4.0  phase estimation and contact detection; BVH reader and writer; fuzz targets.
     0.3.0  LLE weight solver and the locally linear prior (LL-GPDM), back-constrained latent
            dimensions with kernel matrices (RBF on poses or phase, transition similarity).
     0.2.0  GPDM dynamics (sequences, activities, mixture simulation), missing-data inference,
            runtime model (save/load, per-frame step).
     0.1.0  linear algebra, kernels with gradients, GP-LVM, L-BFGS.
*/
#ifndef TPLVM_H_INCLUDED
#define TPLVM_H_INCLUDED

#define TPLVM_VERSION_MAJOR 0
#define TPLVM_VERSION_MINOR 11
#define TPLVM_VERSION_PATCH 0
#define TPLVM_VERSION_STRING "0.11.0"

#include <stddef.h>

#ifndef TPLVM_DEF
#ifdef TPLVM_STATIC
#if defined(__GNUC__) || defined(__clang__)
#define TPLVM_DEF static __attribute__((unused)) /* a TU need not call every function */
#else
#define TPLVM_DEF static
#endif
#else
#define TPLVM_DEF extern
#endif
#endif

#ifdef __cplusplus
extern "C" {
#endif

/* ============================================================================================
   >>types
   ============================================================================================ */

typedef double tplvm_real;

/* One code per cause. The X-list yields both the enum and tplvm_result_string(). */
#define TPLVM__RESULTS(X) \
  X(TPLVM_OK, 0, "success") \
  X(TPLVM_STOP_GRADIENT, 1, "stopped: gradient norm below epsilon") \
  X(TPLVM_STOP_DECREASE, 2, "stopped: relative decrease of the objective below delta") \
  X(TPLVM_STOP_MAX_ITERATIONS, 3, "stopped: maximum number of iterations reached") \
  X(TPLVM_STOP_LINESEARCH, 4, \
    "stopped: the line search could not decrease the objective (rounding near a minimum, " \
    "or a wrong gradient)") \
  X(TPLVM_ALREADY_MINIMIZED, 5, "the starting point already satisfies the gradient test") \
  X(TPLVM_CANCELLED, 6, "cancelled by the progress callback") \
  X(TPLVM_STOP_RESIDUAL, 7, \
    "stopped: the constraint residual is still above the tolerance (best point kept)") \
  X(TPLVM_STOP_MAX_EVALUATIONS, 8, \
    "stopped: maximum number of objective evaluations reached (best point kept)") \
  X(TPLVM_ERR_NULL_ARGUMENT, -1, "a required pointer argument is NULL") \
  X(TPLVM_ERR_OUT_OF_MEMORY, -2, "the allocator returned NULL") \
  X(TPLVM_ERR_INVALID_SIZE, -3, "a size argument is negative, zero or too large") \
  X(TPLVM_ERR_INVALID_STRIDE, -4, "a leading dimension is smaller than the number of columns") \
  X(TPLVM_ERR_TOO_FEW_POINTS, -5, "at least two data points are needed") \
  X(TPLVM_ERR_INVALID_LATENT_DIM, -6, \
    "the latent dimension must satisfy 1 <= Q <= D and Q <= TPLVM_MAX_LATENT (64)") \
  X(TPLVM_ERR_NOT_FINITE, -7, "the data or parameters contain NaN or Inf") \
  X(TPLVM_ERR_NOT_PD, -8, "the matrix is not positive definite") \
  X(TPLVM_ERR_INVALID_KERNEL, -9, "the kernel description is malformed") \
  X(TPLVM_ERR_KERNEL_FULL, -10, "the kernel has no room for another node or parameter") \
  X(TPLVM_ERR_INVALID_HYPERPARAMETER, -11, "a kernel hyperparameter is not positive and finite") \
  X(TPLVM_ERR_INVALID_BACKEND, -12, "the requested linear-algebra backend is not compiled in") \
  X(TPLVM_ERR_INVALID_OPTION, -13, \
    "an option is out of range (0.9.0 and before; now each cause has its code)") \
  X(TPLVM_ERR_INVALID_MAX_EVALUATIONS, -19, "lbfgs: max_evaluations must be >= 0") \
  X(TPLVM_ERR_INVALID_M, -20, "lbfgs: m must be >= 1") \
  X(TPLVM_ERR_INVALID_EPSILON, -21, "lbfgs: epsilon must be >= 0") \
  X(TPLVM_ERR_INVALID_PAST, -22, "lbfgs: past must be >= 0") \
  X(TPLVM_ERR_INVALID_DELTA, -23, "lbfgs: delta must be >= 0") \
  X(TPLVM_ERR_INVALID_MAX_ITERATIONS, -24, "lbfgs: max_iterations must be >= 0") \
  X(TPLVM_ERR_INVALID_MAX_LINESEARCH, -25, "lbfgs: max_linesearch must be >= 1") \
  X(TPLVM_ERR_INVALID_MIN_STEP, -26, "lbfgs: min_step must be > 0") \
  X(TPLVM_ERR_INVALID_MAX_STEP, -27, "lbfgs: max_step must be > min_step") \
  X(TPLVM_ERR_INVALID_FTOL, -28, "lbfgs: ftol must satisfy 0 < ftol < 0.5") \
  X(TPLVM_ERR_INVALID_WOLFE, -29, "lbfgs: wolfe must satisfy ftol < wolfe < 1") \
  X(TPLVM_ERR_INVALID_STEP, -30, "gradient check: step must be > 0 and finite") \
  X(TPLVM_ERR_OBJECTIVE_NOT_FINITE, -31, "the objective is NaN or Inf at the starting point") \
  X(TPLVM_ERR_INVALID_SEQUENCE, -32, \
    "sequence lengths must be >= 2 and sum to the number of frames") \
  X(TPLVM_ERR_INVALID_ACTIVITY, -33, "an activity index or count is out of range") \
  X(TPLVM_ERR_NO_DYNAMICS, -34, "the model has no dynamics") \
  X(TPLVM_ERR_NO_OBSERVED, -35, "a frame has no observed channel (all NaN)") \
  X(TPLVM_ERR_TRUNCATED, -36, "model file: the data ends early") \
  X(TPLVM_ERR_BAD_MAGIC, -37, "model file: not a tplvm runtime model") \
  X(TPLVM_ERR_BAD_VERSION, -38, "model file: unsupported format version") \
  X(TPLVM_ERR_CHECKSUM, -39, "model file: checksum mismatch (corrupted)") \
  X(TPLVM_ERR_CORRUPT, -40, "model file: inconsistent sizes or values") \
  X(TPLVM_ERR_BUFFER_TOO_SMALL, -41, "the output buffer is too small") \
  X(TPLVM_ERR_IO, -42, "a file could not be opened, read or written") \
  X(TPLVM_ERR_INVALID_NEIGHBOURS, -43, "the number of neighbours must satisfy 1 <= K < N") \
  X(TPLVM_ERR_INVALID_COVARIANCE, -44, "the LLE covariance description is malformed") \
  X(TPLVM_ERR_DUPLICATE_POINTS, -45, \
    "a point coincides with its neighbours in the covariance's metric") \
  X(TPLVM_ERR_NOT_PERIODIC, -46, "the sequence has no periodic component to take a phase from") \
  X(TPLVM_ERR_INVALID_KEYFRAMES, -47, \
    "key frames must be at least two, increasing, inside the sequence") \
  X(TPLVM_ERR_PARSE, -48, "motion file: malformed (see the error's line and reason)") \
  X(TPLVM_ERR_SKELETON_MISMATCH, -49, "the motions do not share one skeleton and channel layout") \
  X(TPLVM_ERR_NO_SUCH_JOINT, -50, "a joint index or name is not in the skeleton") \
  X(TPLVM_ERR_ROOT_CHANNELS, -51, \
    "heading-invariant features need a root with 3 position and 3 distinct rotation channels") \
  X(TPLVM_ERR_INVALID_CONSTRAINT, -52, \
    "a constraint's frame, joint or target is out of range or not finite") \
  X(TPLVM_ERR_INVALID_SKELETON, -53, \
    "the skeleton is malformed (parent order, channel layout, axis or offsets)") \
  X(TPLVM_ERR_PHASE_LENGTH, -54, "the phase array's stated length is not the number of frames") \
  X(TPLVM_ERR_JOINT_NAME, -55, \
    "a joint name is empty or holds white space or braces (portable BVH: also quotes, " \
    "backslashes or another joint's name)") \
  X(TPLVM_ERR_TOO_DEEP, -56, \
    "the joint hierarchy is nested deeper than BVH readers take (256 levels)") \
  X(TPLVM_ERR_REPEATED_AXIS, -57, \
    "a joint repeats a rotation or position axis: portable BVH needs distinct ones " \
    "(convert with tplvm_motion_to_bvh)") \
  X(TPLVM_ERR_UNKNOWN_UNIT, -58, \
    "the motion's length unit is not known, so it cannot be converted to metres") \
  X(TPLVM_ERR_NO_FEATURES, -59, \
    "the runtime has no feature mapping (give one to tplvm_runtime_create)") \
  X(TPLVM_ERR_NO_SKELETON, -60, "the runtime has no skeleton (give one to tplvm_runtime_create)") \
  X(TPLVM_ERR_DATA_RANGE, -61, \
    "a data value's magnitude exceeds 1e300 (its differences and squares would overflow)") \
  X(TPLVM_ERR_INVALID_FLAG, -62, "a flag field or argument is neither 0 nor 1") \
  X(TPLVM_ERR_INVALID_ENUM, -63, \
    "an enumerated option (axis, unit, phase kind, BVH flags) is not one of its values") \
  X(TPLVM_ERR_INVALID_TRANSPOSE, -64, \
    "a transpose argument is neither 0 (as is) nor 1 (transposed)") \
  X(TPLVM_ERR_INVALID_MAX_TRIES, -65, "chol: max_tries must be >= 1") \
  X(TPLVM_ERR_INVALID_FLOOR, -66, \
    "a floor (gradient check floor >= 0, dynamics noise_floor) is not finite or out of range") \
  X(TPLVM_ERR_INVALID_REGULARISER, -67, "lle: the regulariser is not finite") \
  X(TPLVM_ERR_INVALID_CONTACT_PARAM, -68, \
    "contacts: level must lie in (0, 1] and half_window be >= 1") \
  X(TPLVM_ERR_INVALID_VARIANCE, -69, \
    "a variance or precision option (ll_sigma2 > 0, x_prior_precision >= 0) is out of range") \
  X(TPLVM_ERR_INVALID_TRANSITION_SET, -70, "a transition set index is outside [0, n_trans)") \
  X(TPLVM_ERR_NOT_SYMMETRIC, -71, "a back-constraint kernel matrix is not symmetric") \
  X(TPLVM_ERR_PHASE_WITH_MATRIX, -72, \
    "a dimension has both a phase back-constraint and a bc_k matrix") \
  X(TPLVM_ERR_NO_DIMENSION, -73, \
    "a per-dimension option (bc_k, bc_phase, ll_nbr and ll_w) marks no latent dimension") \
  X(TPLVM_ERR_NOT_BVH_READY, -74, \
    "a joint has an axis frame or ASF rotation order: convert with tplvm_motion_to_bvh first") \
  X(TPLVM_ERR_INVALID_DROP, -75, \
    "features: the root's channels cannot be dropped, nor every channel") \
  X(TPLVM_ERR_INVALID_ANIMATE_SCALE, -76, \
    "animate: units_per_metre, tolerance and smooth_sigma2 must be >= 0 and finite") \
  X(TPLVM_ERR_INVALID_COUNT, -77, "a count option (max_rounds, max_starts) is negative") \
  X(TPLVM_ERR_INVALID_PENALTY, -78, "animate: the penalty weight mu must be >= 0 and finite") \
  X(TPLVM_ERR_INVALID_FRAME_TIME, -79, \
    "the frame time must be finite and in its range (> 0; runtime: 0 to 3600 s)") \
  X(TPLVM_ERR_INVALID_NAME, -80, "a name is NULL or longer than TPLVM_NAME_MAX - 1 bytes") \
  X(TPLVM_ERR_STATE_MISMATCH, -81, "the runtime state was made for another runtime") \
  X(TPLVM_ERR_INVALID_INDUCING, -82, \
    "sparse: an inducing count out of range, or given without a sparse type") \
  X(TPLVM_ERR_SPARSE_KERNEL, -83, \
    "sparse: the kernel must be a white-free kernel plus one WHITE leaf, at its root") \
  X(TPLVM_ERR_INVALID_JITTER, -84, "sparse: the jitter must be finite") \
  X(TPLVM_ERR_KERNEL_DIMS, -85, "an RBF_ARD leaf's dimensions differ from its inputs'") \
  X(TPLVM_ERR_INVALID_BC_COLS, -86, \
    "bc: bc_cols outside [0, n], or given with a learnt phase or without bc_k")

typedef enum tplvm_result {
#define TPLVM__ENUM(name, value, text) name = value,
  TPLVM__RESULTS(TPLVM__ENUM)
#undef TPLVM__ENUM
      TPLVM_RESULT_MIN = -87
} tplvm_result;

/* Text for a result code ("" with TPLVM_NO_STRINGS, "unknown result" for foreign values). */
TPLVM_DEF const char *tplvm_result_string(tplvm_result r);
/* TPLVM_VERSION_STRING, e.g. "0.2.0" */
TPLVM_DEF const char *tplvm_version(void);

/* Runtime allocator. alloc_fn returns NULL on failure; free_fn accepts NULL. Both get
   user_data. A zero allocator (both NULL) means TPLVM_MALLOC/TPLVM_FREE. */
typedef struct tplvm_allocator {
  void *(*alloc_fn)(size_t size, void *user_data);
  void (*free_fn)(void *ptr, void *user_data);
  void *user_data;
} tplvm_allocator;

typedef enum tplvm_log_level {
  TPLVM_LOG_ERROR,
  TPLVM_LOG_WARN,
  TPLVM_LOG_INFO,
  TPLVM_LOG_LEVEL_COUNT
} tplvm_log_level;

/* Optional logger: called with a level, the result code concerned (or TPLVM_OK), a message
   (NULL with TPLVM_NO_STRINGS) and the header line. Silent when NULL. */
typedef struct tplvm_logger {
  void (*func)(tplvm_log_level level, tplvm_result code, const char *message, int line,
               void *user_data);
  void *user_data;
} tplvm_logger;

/* Linear-algebra backend. DEFAULT is the built-in code (with SIMD micro-kernels where the
   compiler targets them); compiled with TPLVM_USE_OPENBLAS, it is OpenBLAS for matrices of
   order TPLVM_OPENBLAS_MIN_N (4000) and more (a model's N decides for all its work) and the
   built-in code below, where it is as fast or faster. PLAINC forces the built-in code without
   intrinsics, which is always compiled. */
typedef enum tplvm_backend {
  TPLVM_BACKEND_DEFAULT = 0,
  TPLVM_BACKEND_BUILTIN,
  TPLVM_BACKEND_PLAINC,
  TPLVM_BACKEND_OPENBLAS,
  TPLVM_BACKEND_COUNT
} tplvm_backend;

/* Passed by pointer to every function that allocates or logs; NULL means all defaults. Objects
   keep a copy of the context that made them. */
/* Parallel work through the caller's threads (an engine's job system, or the pthreads pool
   below). The library cuts a job into n_tasks independent tasks and calls run once; run calls
   task(arg, i) for every i in [0, n_tasks), in any order on any threads, and returns when all
   have finished. n_threads says how many tasks a job is cut into (at most 64; <= 1, or a NULL
   run: serial). The built-in linear algebra splits its products by rows of the output, each
   row computed as in the serial code, so results are bitwise the same for any n_threads.
   Split today: GEMM and SYRK (and with them the blocked Cholesky, triangular solves and SPD
   inverse) of the public calls and of a model's objective and fit; not yet the kernel and
   gradient loops, prediction or inference. A model keeps the context, so the hook (and its
   user_data) must outlive every object made with it; a model allocates one packing
   workspace per task. */
typedef void (*tplvm_task_fn)(void *arg, int task);
typedef struct tplvm_parallel {
  void (*run)(tplvm_task_fn task, void *arg, int n_tasks, void *user_data);
  void *user_data;
  int n_threads;
} tplvm_parallel;

typedef struct tplvm_context {
  tplvm_allocator allocator; /* default: TPLVM_MALLOC/TPLVM_FREE */
  tplvm_logger logger;       /* default: silent */
  tplvm_backend backend;     /* default: TPLVM_BACKEND_DEFAULT */
  tplvm_parallel parallel;   /* default (zero): serial */
} tplvm_context;

#ifdef TPLVM_PTHREADS
/* A pool of n_threads - 1 POSIX threads (the caller is the last) behind a tplvm_parallel, for
   programs without a job system of their own. Allocates from ctx; TPLVM_ERR_INVALID_SIZE for
   n_threads outside 1..64; the threads wait on a condition variable between jobs. Destroy
   joins them. One pool runs one job at a time: share it between threads only with a lock. */
TPLVM_DEF tplvm_result tplvm_pthreads_create(const tplvm_context *ctx, int n_threads,
                                             tplvm_parallel *out);
TPLVM_DEF void tplvm_pthreads_destroy(tplvm_parallel *p);
#endif

/* ============================================================================================
   >>linalg   row-major, lower-triangular factors: A = L L^T
   Allocation: every function here that takes a context allocates, with the built-in
   backends, one packing workspace from it per call (17 KB for tiny matrices, 87 KB at 64
   rows, 0.95 MB at 256, 2.5 MB at 1024, 6.7 MB at 4096: it grows with the largest
   dimension; tplvm_chol_factor_jitter also an n x n copy) and frees it before returning; with
   OpenBLAS only that copy. TPLVM_ERR_OUT_OF_MEMORY when that allocation fails, nothing changed.
   The models keep one such workspace of their own, so their objectives and steps do not
   allocate; call these for one-off work, not per frame.
   ============================================================================================ */

/* Details of a Cholesky factorisation. */
typedef struct tplvm_chol_info {
  int failed_pivot;  /* 0-based index of the first non-positive pivot, -1 on success */
  int tries;         /* factorisations attempted (1 without jitter) */
  tplvm_real jitter; /* value added to the diagonal in the successful try (0 if none) */
} tplvm_chol_info;

/* In-place Cholesky factorisation A = L L^T of the n x n SPD matrix a (lower triangle read,
   L written into it; the strict upper triangle is neither read nor written).
   Args: ctx (optional), n >= 1, a (in/out, n x n, lda >= n), info (out, optional).
   Returns: TPLVM_OK; TPLVM_ERR_NOT_PD (a holds partial work, info->failed_pivot says where);
   INVALID_SIZE, INVALID_STRIDE, INVALID_BACKEND, OUT_OF_MEMORY leave a untouched.
   Allocates the packing workspace from ctx. Distinct a may be factored concurrently. */
TPLVM_DEF tplvm_result tplvm_chol_factor(const tplvm_context *ctx, int n, tplvm_real *a, size_t lda,
                                         tplvm_chol_info *info);

/* As tplvm_chol_factor, but on failure retries with jitter added to the diagonal: first
   1e-10 * mean|a_ii|, then ten times more each try, up to max_tries tries in all (>= 1, else
   TPLVM_ERR_INVALID_MAX_TRIES). On NOT_PD a is restored to its input. info (optional) reports
   the tries, the jitter used (0 on failure) and the last failed pivot. Allocates from ctx the
   packing workspace and an n x n copy of a; a success with jitter is logged at LOG_WARN. */
TPLVM_DEF tplvm_result tplvm_chol_factor_jitter(const tplvm_context *ctx, int n, tplvm_real *a,
                                                size_t lda, int max_tries, tplvm_chol_info *info);

/* Solve L X = B (trans = 0) or L^T X = B (trans = 1) in place. l (in, n x n, ldl >= n) holds
   L in its lower triangle; b (in/out, n x m, ldb >= m) is overwritten by X; n, m >= 1.
   Returns TPLVM_OK or INVALID_SIZE, INVALID_STRIDE, INVALID_TRANSPOSE, INVALID_BACKEND,
   OUT_OF_MEMORY (b untouched). Allocates the packing workspace from ctx. */
TPLVM_DEF tplvm_result tplvm_trsm_lower(const tplvm_context *ctx, int trans, int n, int m,
                                        const tplvm_real *l, size_t ldl, tplvm_real *b, size_t ldb);

/* Solve A X = B given the Cholesky factor of A: l (in, n x n, ldl >= n, L in its lower
   triangle), b (in/out, n x m, ldb >= m) overwritten by X. Errors as tplvm_trsm_lower's
   (but no transpose). Allocates the packing workspace from ctx. */
TPLVM_DEF tplvm_result tplvm_chol_solve(const tplvm_context *ctx, int n, int m, const tplvm_real *l,
                                        size_t ldl, tplvm_real *b, size_t ldb);

/* ln|A| = 2 sum ln L_ii from the factor l (in, n x n, ldl >= n) into *logdet (out).
   TPLVM_ERR_NOT_PD if a diagonal entry is <= 0 or Inf; INVALID_SIZE, INVALID_STRIDE.
   No context (errors not logged), no allocation. */
TPLVM_DEF tplvm_result tplvm_chol_logdet(int n, const tplvm_real *l, size_t ldl,
                                         tplvm_real *logdet);

/* Overwrite the factor L (lower triangle of a: in/out, n x n, lda >= n) by the full
   symmetric inverse of A = L L^T, both triangles filled. TPLVM_ERR_NOT_PD (a untouched) when
   a diagonal entry of L is <= 0 or Inf; INVALID_SIZE, INVALID_STRIDE, INVALID_BACKEND,
   OUT_OF_MEMORY. Allocates the packing workspace from ctx. */
TPLVM_DEF tplvm_result tplvm_chol_inverse(const tplvm_context *ctx, int n, tplvm_real *a,
                                          size_t lda);

/* C = alpha op(A) op(B) + beta C, op(A) m x k, op(B) k x n, C (in/out) m x n; trans flags 0
   or 1 (else TPLVM_ERR_INVALID_TRANSPOSE); each ld >= its stored matrix's columns (a: k, or m
   when transposed). With beta = 0, C is not read (it may hold NaN). INVALID_SIZE (a size < 1),
   INVALID_STRIDE, INVALID_BACKEND, OUT_OF_MEMORY. Allocates the packing workspace from ctx. */
TPLVM_DEF tplvm_result tplvm_gemm(const tplvm_context *ctx, int transa, int transb, int m, int n,
                                  int k, tplvm_real alpha, const tplvm_real *a, size_t lda,
                                  const tplvm_real *b, size_t ldb, tplvm_real beta, tplvm_real *c,
                                  size_t ldc);

/* Lower triangle of C = alpha A A^T + beta C, a (in, n x k, lda >= k), c (in/out, n x n,
   ldc >= n); the strict upper triangle untouched. INVALID_SIZE, INVALID_STRIDE,
   INVALID_BACKEND, OUT_OF_MEMORY. Allocates the packing workspace from ctx. */
TPLVM_DEF tplvm_result tplvm_syrk_lower(const tplvm_context *ctx, int n, int k, tplvm_real alpha,
                                        const tplvm_real *a, size_t lda, tplvm_real beta,
                                        tplvm_real *c, size_t ldc);

/* ============================================================================================
   >>kernels
   A kernel is a small expression tree stored by value: leaves (RBF, white, bias, linear) and
   binary nodes (sum, element-wise product, paper Sec. 4.3), added child-first so the last node
   added is the root. Each non-root node is used by exactly one parent. Hyperparameters live in
   log_params, in node order:
     RBF     theta1 exp(-theta2/2 |x-x'|^2)    [ln theta1 (variance), ln theta2 (inverse width)]
     WHITE   delta(x,x') / theta3              [ln theta3 (noise precision, as in the paper)]
     BIAS    b                                 [ln b]
     LINEAR  s x.x'                            [ln s]
     RBF_ARD theta1 exp(-1/2 sum_c w_c (x_c - x'_c)^2)  [ln theta1, ln w_1 .. ln w_dims]
             (automatic relevance determination: one inverse width per input dimension; at
             most one such leaf in a kernel, whose inputs must have dims dimensions, else
             TPLVM_ERR_KERNEL_DIMS. GPy's RBF(ARD=True) lengthscale l_c is w_c = 1/l_c^2;
             GPmat's rbfard inverseWidth g and inputScales s_c give w_c = g s_c.)
   WHITE is non-zero only between a point and itself: on the diagonal of K(X,X), never in the
   cross kernel K(X,X*). The paper's kernel, RBF + WHITE (in either order), has its own loops
   for K(X,X) and the gradient contraction; any other tree goes through the general evaluator,
   with the same results to rounding.
   ============================================================================================ */

#define TPLVM_KERNEL_MAX_NODES 16
#define TPLVM_KERNEL_MAX_PARAMS 16

typedef enum tplvm_kernel_type {
  TPLVM_KERNEL_RBF,
  TPLVM_KERNEL_WHITE,
  TPLVM_KERNEL_BIAS,
  TPLVM_KERNEL_LINEAR,
  TPLVM_KERNEL_SUM,
  TPLVM_KERNEL_PRODUCT,
  TPLVM_KERNEL_RBF_ARD, /* after the others: files store the type's value */
  TPLVM_KERNEL_TYPE_COUNT
} tplvm_kernel_type;

typedef struct tplvm_kernel_node {
  tplvm_kernel_type type;
  int a, b;  /* children (SUM, PRODUCT), earlier node indices; -1 for leaves */
  int param; /* first index in log_params (leaves), -1 for binary nodes */
  int dims;  /* RBF_ARD: its input dimensions, 1 .. TPLVM_KERNEL_MAX_PARAMS - 1; else 0 */
} tplvm_kernel_node;

typedef struct tplvm_kernel {
  int n_nodes;  /* nodes in use, 1..TPLVM_KERNEL_MAX_NODES; the last is the root */
  int n_params; /* log hyperparameters in use, in node order */
  tplvm_kernel_node node[TPLVM_KERNEL_MAX_NODES];
  tplvm_real log_params[TPLVM_KERNEL_MAX_PARAMS]; /* natural logs, each |ln| < 700 */
} tplvm_kernel;

/* Empty kernel (no nodes). */
TPLVM_DEF void tplvm_kernel_init(tplvm_kernel *k);
/* The paper's pose kernel: RBF(theta1, theta2) + WHITE(theta3), natural units, into k (out;
   untouched on error). TPLVM_ERR_INVALID_HYPERPARAMETER as the add functions below. */
TPLVM_DEF tplvm_result tplvm_kernel_init_rbf_white(tplvm_kernel *k, tplvm_real theta1,
                                                   tplvm_real theta2, tplvm_real theta3);
/* Add a node to k (in/out; unchanged on error); *node (optional) gets its index. Leaf values
   are in natural units: > 0, finite, |ln v| < 700 (else TPLVM_ERR_INVALID_HYPERPARAMETER).
   SUM and PRODUCT take two distinct earlier nodes a, b that no other binary node uses (else
   TPLVM_ERR_INVALID_KERNEL). TPLVM_ERR_KERNEL_FULL past TPLVM_KERNEL_MAX_NODES nodes or
   TPLVM_KERNEL_MAX_PARAMS parameters. No context (errors not logged), no allocation. */
TPLVM_DEF tplvm_result tplvm_kernel_add_rbf(tplvm_kernel *k, tplvm_real variance,
                                            tplvm_real inv_width, int *node);
TPLVM_DEF tplvm_result tplvm_kernel_add_white(tplvm_kernel *k, tplvm_real precision, int *node);
TPLVM_DEF tplvm_result tplvm_kernel_add_bias(tplvm_kernel *k, tplvm_real variance, int *node);
TPLVM_DEF tplvm_result tplvm_kernel_add_linear(tplvm_kernel *k, tplvm_real variance, int *node);
/* RBF_ARD: variance and dims inverse widths (inv_widths, dims entries), each as a leaf value. */
TPLVM_DEF tplvm_result tplvm_kernel_add_rbf_ard(tplvm_kernel *k, tplvm_real variance, int dims,
                                                const tplvm_real *inv_widths, int *node);
TPLVM_DEF tplvm_result tplvm_kernel_add_sum(tplvm_kernel *k, int a, int b, int *node);
TPLVM_DEF tplvm_result tplvm_kernel_add_product(tplvm_kernel *k, int a, int b, int *node);
/* Structure and parameter checks: TPLVM_ERR_INVALID_KERNEL (no node, a bad tree or parameter
   index) or TPLVM_ERR_NOT_FINITE (log_params). No context, no allocation. */
TPLVM_DEF tplvm_result tplvm_kernel_validate(const tplvm_kernel *k);

/* K(X,X) into kmat (out, n x n, ldk >= n), both triangles, white on the diagonal, at the
   points x (in, n x q, ldx >= q; n, q >= 1). Errors: the kernel's (INVALID_KERNEL, NOT_FINITE),
   INVALID_SIZE, INVALID_STRIDE, NOT_FINITE (x), OUT_OF_MEMORY. Allocates (q + 2 n_nodes + 4) n
   doubles of scratch from ctx for the call. */
TPLVM_DEF tplvm_result tplvm_kernel_matrix(const tplvm_context *ctx, const tplvm_kernel *k, int n,
                                           int q, const tplvm_real *x, size_t ldx, tplvm_real *kmat,
                                           size_t ldk);
/* K(X,X*) into kmat (out, n x m, ldk >= m); white contributes nothing. x (in, n x q,
   ldx >= q), xs (in, m x q, ldxs >= q). Errors as tplvm_kernel_matrix's. Allocates
   (q + 2 n_nodes + 4) m doubles of scratch from ctx. */
TPLVM_DEF tplvm_result tplvm_kernel_cross(const tplvm_context *ctx, const tplvm_kernel *k, int n,
                                          int m, int q, const tplvm_real *x, size_t ldx,
                                          const tplvm_real *xs, size_t ldxs, tplvm_real *kmat,
                                          size_t ldk);
/* diag K(X*,X*) into d (out, n): k(x,x) for each of the n rows of x (in, n x q, ldx >= q);
   include_white nonzero adds the white terms. Errors as tplvm_kernel_matrix's, unlogged (no
   context); no allocation. */
TPLVM_DEF tplvm_result tplvm_kernel_diag(const tplvm_kernel *k, int n, int q, const tplvm_real *x,
                                         size_t ldx, int include_white, tplvm_real *d);
/* Gradient contractions of K = K(X,X) with a given n x n matrix G (any, not only symmetric):
     dx[i*lddx + c] = sum_ij G_ij dK_ij / dX_ic       (optional, n x q)
     dtheta[p]      = sum_ij G_ij dK_ij / d ln(theta_p) (optional, k->n_params)
   x (in, n x q, ldx >= q), g (in, n x n, ldg >= n, finite), dx with lddx >= q. Outputs are
   overwritten, not accumulated. Errors as tplvm_kernel_matrix's, NOT_FINITE also for G.
   O(n^2 q) time; allocates (2 q + 2 n_nodes + 4) n doubles of scratch from ctx. */
TPLVM_DEF tplvm_result tplvm_kernel_gradient(const tplvm_context *ctx, const tplvm_kernel *k, int n,
                                             int q, const tplvm_real *x, size_t ldx,
                                             const tplvm_real *g, size_t ldg, tplvm_real *dx,
                                             size_t lddx, tplvm_real *dtheta);

/* ============================================================================================
   >>optim    L-BFGS (Nocedal 1980) with a line search enforcing the strong Wolfe conditions
   ============================================================================================ */

/* Returns f(x) and writes the gradient into g. A NaN or Inf return tells the line search the
   trial point is unusable; it then shortens the step. */
typedef tplvm_real (*tplvm_evaluate_fn)(void *user, const tplvm_real *x, tplvm_real *g, int n);

typedef struct tplvm_lbfgs_progress {
  const tplvm_real *x, *g; /* current iterate and its gradient (n entries) */
  int n;
  int iteration;    /* 1-based count of completed iterations */
  int evaluations;  /* objective evaluations so far */
  tplvm_real fx;    /* the objective at x */
  tplvm_real xnorm; /* |x|, Euclidean */
  tplvm_real gnorm; /* |g|, Euclidean (the gradient test compares it with epsilon max(1, |x|)) */
  tplvm_real step;  /* the step length the line search took to reach x */
} tplvm_lbfgs_progress;

/* Called after each iteration; return nonzero to stop the run with TPLVM_CANCELLED. */
typedef int (*tplvm_progress_fn)(void *user, const tplvm_lbfgs_progress *p);

/* Fill with tplvm_lbfgs_param_init; every field is validated (one error code per field). */
typedef struct tplvm_lbfgs_param {
  int m;               /* corrections kept; default 8; 1..1024 */
  tplvm_real epsilon;  /* stop when |g| <= epsilon max(1,|x|); default 1e-5; >= 0 */
  int past;            /* distance for the decrease test, 0 disables it; default 5; 0..64 */
  tplvm_real delta;    /* stop when f[k-past]-f[k] <= delta max(1,|f[k]|); 1e-10; >= 0 */
  int max_iterations;  /* 0 means no limit; default 1000; >= 0 */
  int max_linesearch;  /* evaluations per line search; default 40; >= 1 */
  tplvm_real min_step; /* smallest step; default 1e-20; > 0 */
  tplvm_real max_step; /* largest step; default 1e20; > min_step */
  tplvm_real ftol;     /* sufficient decrease (Armijo) constant c1; default 1e-4; (0, 0.5) */
  tplvm_real wolfe;    /* curvature constant c2 (strong Wolfe); default 0.9; (ftol, 1) */
  int max_evaluations; /* objective evaluations in all, 0 means no limit; default 0; >= 0 */
} tplvm_lbfgs_param;

/* What a run did. */
typedef struct tplvm_lbfgs_info {
  tplvm_result status;
  int iterations, evaluations;
  tplvm_real fx, gnorm;
} tplvm_lbfgs_info;

/* Fill p with the defaults above (NULL: nothing). */
TPLVM_DEF void tplvm_lbfgs_param_init(tplvm_lbfgs_param *p);
/* Check every field of p: TPLVM_OK, or the first bad field's own code (TPLVM_ERR_INVALID_M,
   _EPSILON, _PAST, _DELTA, _MAX_ITERATIONS, _MAX_LINESEARCH, _MIN_STEP, _MAX_STEP, _FTOL,
   _WOLFE, _MAX_EVALUATIONS; NULL_ARGUMENT for no p). No context (not logged), no allocation. */
TPLVM_DEF tplvm_result tplvm_lbfgs_param_validate(const tplvm_lbfgs_param *p);
/* Bytes of workspace tplvm_lbfgs needs for n variables and m corrections (0 when n < 1,
   m < 1 or the size overflows). */
TPLVM_DEF size_t tplvm_lbfgs_workspace_size(int n, int m);

/* Minimise f from x (in: start, out: the best point found, always, whatever the return).
   Parameters: ctx (optional), n >= 1, x (in/out), fx (out, optional: f at x), evaluate,
   progress (optional), user (passed to both), param (optional: NULL means defaults),
   work (optional: tplvm_lbfgs_workspace_size(n, m) bytes, any alignment; NULL allocates from
   ctx once), report (optional).
   Return: a positive stop reason (TPLVM_STOP_*, TPLVM_ALREADY_MINIMIZED, TPLVM_CANCELLED),
   or an error: INVALID_SIZE (n < 1 or too large), the bad param field's code, NOT_FINITE (x0),
   TPLVM_ERR_OBJECTIVE_NOT_FINITE (f or g at x0; report filled), OUT_OF_MEMORY.
   Allocates nothing when work is given, else the workspace from ctx once at the start. */
TPLVM_DEF tplvm_result tplvm_lbfgs(const tplvm_context *ctx, int n, tplvm_real *x, tplvm_real *fx,
                                   tplvm_evaluate_fn evaluate, tplvm_progress_fn progress,
                                   void *user, const tplvm_lbfgs_param *param, void *work,
                                   tplvm_lbfgs_info *report);

typedef struct tplvm_gradient_info {
  tplvm_real max_error;     /* max_i |g_i - fd_i| / max(|g|_inf, tiny): normwise relative */
  tplvm_real max_rel_error; /* max_i |g_i - fd_i| / max(|g_i|, |fd_i|, floor) */
  int worst_index;          /* index of the largest componentwise error */
} tplvm_gradient_info;

/* Compare evaluate's gradient at x (in/out, n >= 1; restored on return) with fourth-order
   central differences, step h_i = step * max(1, |x_i|) (step 0 means 1e-4; else > 0 and
   finite, TPLVM_ERR_INVALID_STEP); floor (>= 0, TPLVM_ERR_INVALID_FLOOR) guards the
   componentwise ratio; out (out, required). Errors also INVALID_SIZE, NOT_FINITE (x),
   OBJECTIVE_NOT_FINITE (f or g at x), OUT_OF_MEMORY. Allocates 2 n doubles from ctx. */
TPLVM_DEF tplvm_result tplvm_check_gradient(const tplvm_context *ctx, tplvm_evaluate_fn evaluate,
                                            void *user, int n, tplvm_real *x, tplvm_real step,
                                            tplvm_real floor, tplvm_gradient_info *out);

/* ============================================================================================
   >>priors   the locally linear prior and topology (paper Secs. 3.1, 4.1-4.3, Eqs. 4, 6-9)
   Locally linear embedding weights (Sec. 3.1, Eq. 4; Sec. 4.1, Eqs. 6-8):
   For point i and two of its neighbours j, l the local covariance C_jl(i) is a tree of
   terms combined by sums and element-wise products (Sec. 4.3), each node one of:
     EUCLIDEAN   (f_i - f_j) . (f_i - f_l) on features f (n x dim): the data Y (Eq. 4), or
                 cos(phase) (Eq. 7) or sin(phase) (Eq. 8) as one-column features
     TRANSITION  1 - delta_jl exp(-beta (t_j - t_l)^2), delta_jl = 1 when frames j and l are in
                 the same transition set: Eq. 6 literally (NOTES: transition covariances)
     TRANSITION_CENTRED  Eq. 6 read as a distance and centred at i like Eq. 4 (same fields as
                 TRANSITION; NOTES: transition covariances)
   The K neighbours of i are the points with the smallest C_jj(i) (for EUCLIDEAN, the squared
   distance); their weights solve the regularised local system and sum to one (NOTES: LLE
   regulariser, which also relates r to scikit-learn's reg).
   ============================================================================================ */

#define TPLVM_COV_MAX_NODES 8

typedef enum tplvm_cov_type {
  TPLVM_COV_EUCLIDEAN,
  TPLVM_COV_TRANSITION,
  TPLVM_COV_SUM,
  TPLVM_COV_PRODUCT,
  TPLVM_COV_TRANSITION_CENTRED,
  TPLVM_COV_TYPE_COUNT
} tplvm_cov_type;

typedef struct tplvm_cov_node {
  tplvm_cov_type type;
  int a, b;            /* SUM, PRODUCT: children, earlier node indices */
  const tplvm_real *f; /* EUCLIDEAN: n x dim features with leading dimension ldf */
  size_t ldf;          /* EUCLIDEAN: >= dim */
  int dim;             /* EUCLIDEAN: feature columns, >= 1 */
  const tplvm_real *t; /* TRANSITION: frame time of each point (n) */
  const int *set;      /* TRANSITION: transition set of each point, -1 for none (n) */
  tplvm_real beta;     /* TRANSITION: > 0 */
} tplvm_cov_node;

/* Nodes are given child-first; the last one is the root. Zero-initialise, then fill. */
typedef struct tplvm_lle_cov {
  int n_nodes;
  tplvm_cov_node node[TPLVM_COV_MAX_NODES];
} tplvm_lle_cov;

/* LLE reconstruction weights of n points: nbr (out, n x k) the neighbours of each point in
   increasing C_jj(i), w (out, n x k) their weights, each row summing to one. reg < 0 means
   the default 1e-3. Errors: TPLVM_ERR_INVALID_NEIGHBOURS (k < 1 or k >= n),
   TPLVM_ERR_INVALID_COVARIANCE, TPLVM_ERR_NOT_FINITE (features), TPLVM_ERR_DUPLICATE_POINTS
   (a local covariance that is all zero, or singular even regularised: a pivot below
   1e-13 of its scale), TOO_FEW_POINTS (n < 2), INVALID_REGULARISER (reg not finite),
   INVALID_SIZE; outputs untouched then. Neighbours tied in C_jj(i) are taken in index
   order (a transition term alone gives every set member C_jj = 0). O(n^2 (dim + k) + n k^3);
   allocates O(n k) scratch from ctx for the call. */
TPLVM_DEF tplvm_result tplvm_lle_weights(const tplvm_context *ctx, int n, const tplvm_lle_cov *cov,
                                         int k, tplvm_real reg, int *nbr, tplvm_real *w);

/* Phase of a periodic sequence (paper Sec. 4.1 and footnote 4), for the phase covariances and
   kernels above. By Fourier analysis: the fundamental frequency is the maximum over
   frequencies between 1.5 cycles per sequence and 0.5 cycles per frame of the power summed over
   the centred channels (refined by a parabola through the grid's peak); phase[t] =
   2 pi f t + phi0 in [0, 2 pi), phi0 such that the strongest channel's fundamental peaks at
   phase 0. phase (out, t entries); period (optional) gets 1/f in frames. t >= 4 frames, y is
   t x d (in, ldy >= d). TPLVM_ERR_NOT_PERIODIC for a constant sequence; INVALID_SIZE,
   INVALID_STRIDE, NOT_FINITE. No allocation (so no context; errors are not logged). */
TPLVM_DEF tplvm_result tplvm_phase_fourier(int t, int d, const tplvm_real *y, size_t ldy,
                                           tplvm_real *phase, tplvm_real *period);
/* Phase by interpolation between key frames (e.g. the left-foot contacts): keys[0..n_keys)
   increasing frame indices in [0, t), key j has phase phase0 + 2 pi j; linear in between and
   extrapolated with the nearest interval's rate; phase (out, t entries) in [0, 2 pi).
   TPLVM_ERR_INVALID_KEYFRAMES (fewer than two, not increasing, outside [0, t)), INVALID_SIZE
   (t < 1), NOT_FINITE (phase0). No context, no allocation. */
TPLVM_DEF tplvm_result tplvm_phase_keyframes(int t, int n_keys, const int *keys, tplvm_real phase0,
                                             tplvm_real *phase);
/* Foot contacts from a height signal (e.g. a heel's height above the ground, one value per
   frame at height[k * stride]): contact[k] = 1 at the frames where the height comes down
   through min + level (max - min) (the strike: below it, the frame before above it), ignoring
   a new strike within half_window frames of the previous one; else 0. A sequence that starts
   below the level starts with a contact. *count (optional) gets their number. Such frames
   form a transition set (paper Secs. 4.1-4.2). contact (out, t entries). level in (0, 1]
   and half_window >= 1 (else TPLVM_ERR_INVALID_CONTACT_PARAM); INVALID_SIZE (t < 1,
   stride < 1), NOT_FINITE (height). No context, no allocation. */
TPLVM_DEF tplvm_result tplvm_detect_contacts(int t, const tplvm_real *height, size_t stride,
                                             tplvm_real level, int half_window, int *contact,
                                             int *count);

/* Transition similarity of paper Eq. 9 for back-constraints: K_ij = sum_m sum_l delta_ml
   k(t_i, s_m) k(t_j, s_l), k(t, s) = exp(-gamma/2 (t - s)^2), over the n_trans transition
   frames s (times) with their sets (delta_ml = 1 when s_m and s_l are in the same set; set
   indices in [0, n_trans), else TPLVM_ERR_INVALID_TRANSITION_SET). gamma > 0 and finite (else
   TPLVM_ERR_INVALID_HYPERPARAMETER). t (in, n), s and set (in, n_trans); K (out, n x n,
   ldk >= n). INVALID_SIZE (n or n_trans < 1), INVALID_STRIDE, NOT_FINITE (t, s). No context,
   no allocation. */
TPLVM_DEF tplvm_result tplvm_transition_similarity(int n, const tplvm_real *t, int n_trans,
                                                   const tplvm_real *s, const int *set,
                                                   tplvm_real gamma, tplvm_real *kmat, size_t ldk);
/* Transition gate (beyond the paper): G_ij = (1 - w_i)(1 - w_j), w_i = max_m
   exp(-gamma/2 (t_i - s_m)^2) over the n_trans transition frames s, so G is 0 on the rows and
   columns of the transition frames and near 1 away from them; use K_Y o G + K_trans as a
   back-constraint (NOTES: transition gate). t (in, n), s (in, n_trans), G (out, n x n,
   ldg >= n). gamma > 0 and finite (else TPLVM_ERR_INVALID_HYPERPARAMETER); t, s finite
   (TPLVM_ERR_NOT_FINITE); INVALID_SIZE, INVALID_STRIDE. No context, no allocation. */
TPLVM_DEF tplvm_result tplvm_transition_gate(int n, const tplvm_real *t, int n_trans,
                                             const tplvm_real *s, tplvm_real gamma, tplvm_real *g,
                                             size_t ldg);

/* ============================================================================================
   >>dynamics the GPDM prior a model can carry (paper Eq. 2), over sequences and activities
   Its description sits here, ahead of the model's that holds it; its terms are computed with
   the model's objective (>>impl-models); a fitted model's dynamics are queried, predicted,
   mixed and simulated in >>infer.
   ============================================================================================ */

#define TPLVM_MAX_ACTIVITIES 8

/* Latent dynamics: the GPDM prior of paper Eq. 2 (footnote 3; Wang, Fleet & Hertzmann 2008)
   over several sequences and activities. Sequences are consecutive runs of rows of Y; pairs
   (x_t, x_t+1) never cross a sequence boundary. Each activity has its own dynamics kernel and
   hyperparameters (a block-diagonal dynamics kernel, paper Sec. 4.4). For activity a with
   inputs X_in (the x_t of its pairs) and outputs Z (x_t+1, or x_t+1 - x_t with differences):
     L_dyn = sum_a w [Q/2 ln|K_a| + 1/2 tr(K_a^-1 Z_a Z_a^T)] + 1/2 sum_s |x_s1|^2
             + sum ln alpha                            (w = D/Q when balanced, else 1)
   (the first-frame term unless no_first_prior)
   K_a = K_X(X_in) of the activity's kernel; x_s1 is the first frame of sequence s. A noise
   floor keeps learnt dynamics noise from collapsing (NOTES: noise floor). Errors, from
   tplvm_gplvm_create: INVALID_SEQUENCE, INVALID_ACTIVITY, INVALID_FLAG, INVALID_FLOOR and the
   kernel's codes. */
typedef struct tplvm_dynamics_desc {
  int n_sequences;            /* 0: no dynamics (a plain GP-LVM); else >= 1 */
  const int *seq_length;      /* frames of each sequence (>= 2), summing to n, in row order */
  const int *seq_activity;    /* activity of each sequence in [0, n_activities); NULL: all 0 */
  int n_activities;           /* 0 means 1; 1 .. TPLVM_MAX_ACTIVITIES (8) */
  const tplvm_kernel *kernel; /* every activity's start; NULL: RBF(1,1)+LINEAR(1)+WHITE(100) */
  int differences;            /* 1: dynamics of x_t+1 - x_t; default 0: of x_t+1 */
  int fix_hyperparameters;    /* 1: alpha fixed, left out of the packed vector; default 0 */
  int balanced;               /* 1: weight the dynamics terms by D/Q (Wang); default 0: by 1 */
  tplvm_real noise_floor;     /* finite; 0: 1e-3; < 0: none, plain MAP (NOTES: noise floor) */
  int no_first_prior;         /* 1: drop 1/2 |x_s1|^2 (GPmat's default); default 0: keep it */
} tplvm_dynamics_desc;

/* ============================================================================================
   >>models   GP-LVM
   Objective (paper Eq. 1 with the hyperprior of Eq. 5), a negative log posterior:
     L(X, theta) = D/2 ln|K| + 1/2 tr(K^-1 Y Y^T) + sum_p ln theta_p
                   [+ lambda/2 |X|_F^2]  [+ ND/2 ln(2 pi)  (+ NQ/2 ln(2 pi/lambda))]
   K = K(X,X) of the model's kernel. Y is the data after centring (and scaling when asked).
   With the locally linear prior it adds (1/sigma^2) sum_c |x_c - W_c x_c|^2 (Eq. 5; its
   normalising constant is left out even with include_constants, as the paper does).
   With dynamics the objective adds L_dyn (below; the GPDM, L_GPLVM + L_dyn) and the constants
   then include (sum_a n_a + n_sequences) Q/2 ln(2 pi).
   A sparse model (tplvm_sparse_desc) replaces the pose term's K by its DTC, FITC or VFE form
   (NOTES: sparse approximations), and each sparse activity's term likewise.
   Packed parameter vector, length N*Q + n_params (+ M * n_dyn_params) (+ n_bc): X row-major
   (x_11 .. x_1Q, x_21 ..), then the pose kernel's log hyperparameters in node order, then
   those of each activity's dynamics kernel (activity 0 first) unless they are fixed, then the
   learnt inducing inputs (the pose GP's m x Q, then each sparse activity's, row-major), then one
   bias a_c0 per back-constrained dimension (then the n phases when the phase is learnt). For
   a back-constrained dimension c the entries
   (i, c) of the first block hold a_ci instead of x_ic. The gradient is with respect to that
   vector (so with respect to ln theta for the hyperparameters, to a for the constraints).
   ============================================================================================ */

typedef struct tplvm_gplvm tplvm_gplvm;

/* The largest latent dimension Q any model or runtime takes (TPLVM_ERR_INVALID_LATENT_DIM
   above it); it sizes the fixed per-dimension arrays. */
#define TPLVM_MAX_LATENT 64

/* Sparse approximations of the pose GP and of each activity's dynamics GP, on inducing inputs
   Z instead of all the frames (NOTES: sparse approximations): O(N M^2 + M^3) per evaluation,
   O(N M) memory, and the model forms no N x N matrix (except the kernel matrices of
   dimensions back-constrained by them, N x N each). The kernel must be a white-free kernel
   plus one WHITE leaf at its root, in either order, the noise (TPLVM_ERR_SPARSE_KERNEL
   otherwise). Zero: exact. */
typedef enum tplvm_sparse_type {
  TPLVM_SPARSE_NONE, /* exact GPs */
  TPLVM_SPARSE_DTC,  /* deterministic training conditional (projected process) */
  TPLVM_SPARSE_FITC, /* fully independent training conditional (Snelson & Ghahramani 2006) */
  TPLVM_SPARSE_VFE,  /* the variational bound of Titsias (2009): DTC plus a trace term */
  TPLVM_SPARSE_TYPE_COUNT
} tplvm_sparse_type;

typedef struct tplvm_sparse_desc {
  tplvm_sparse_type type; /* NONE (default): exact, and the fields below must be zero */
  int m;                  /* pose GP inducing inputs, 1 <= m <= n; 0: the pose GP exact */
  const tplvm_real *z;    /* m x q starting inputs (ld q), finite; NULL: latent points evenly
                             spaced in row order */
  int dyn_m;              /* each activity's dynamics GP: min(dyn_m, its pairs) inducing
                             inputs, evenly spaced pair inputs; 0: exact dynamics (N x N: at
                             large N set it with m); <= n */
  int fix_inducing;       /* 1: every Z stays where it starts (out of the packed vector); 0 */
  tplvm_real jitter;      /* on K_uu's diagonal, times its mean diagonal: 0: 1e-6; < 0: none */
} tplvm_sparse_desc;

/* What to make: zero-initialise, then set n, d, q, y, ldy; every other zero field means its
   default. Locally linear prior (paper Eq. 5): (1/ll_sigma2) sum_c sum_i (x_ic - sum_j w_cij
   x_jc)^2 over the latent dimensions c whose neighbours and weights (tplvm_lle_weights) are
   given, each dimension with its own neighbourhood (Sec. 4.1); with dynamics, the LL-GPDM.
   Back-constraints (Eq. 3, Sec. 4.2) and the learnable phase: NOTES. */
typedef struct tplvm_gplvm_desc {
  int n, d, q;                  /* frames >= 2, data dimensions >= 1, latent 1 <= q <= min(d, 64) */
  const tplvm_real *y;          /* n x d data, copied; finite, |Y| <= 1e300 (else DATA_RANGE) */
  size_t ldy;                   /* leading dimension of y; 0 means d; else >= d */
  const tplvm_kernel *kernel;   /* pose kernel, copied; NULL: RBF + white (defaults below) */
  const tplvm_real *x_init;     /* n x q starting latent positions (ld q), finite; NULL: PCA */
  tplvm_real x_prior_precision; /* lambda of a Gaussian prior on X; 0: none; >= 0, finite */
  int scale_data;        /* 1: divide each channel by its std (tplvm_gplvm_normalisation); 0 */
  int no_hyper_prior;    /* 1: drop sum ln theta (GPy's convention); default 0: keep it */
  int no_centre;         /* 1: keep Y's mean (GPy; scales are then RMS about 0); 0: centre */
  int include_constants; /* 1: add the Gaussian normalising constants; default 0 */
  tplvm_dynamics_desc dynamics; /* the GPDM prior (>>dynamics); zero: none */
  const int *const *ll_nbr; /* LL prior: q pointers (NULL: none there) to n x ll_k; NULL: none */
  const tplvm_real *const *ll_w; /* its weights, n x ll_k, non-NULL exactly where ll_nbr is */
  int ll_k;                      /* neighbours per point, 1 <= ll_k < n, when the prior is used */
  tplvm_real ll_sigma2;          /* sigma^2 of the LL prior; > 0 and finite when it is used */
  const tplvm_real *const *bc_k; /* q n x n or NULL; NULL: none (NOTES: back-constraints) */
  int bc_cols;              /* 0: bc_k's matrices are n x n; else 1..n, each n x bc_cols (NOTES) */
  const int *bc_phase;      /* q TPLVM_PHASE_*; NULL: no learnable phase (NOTES: learnable phase) */
  const tplvm_real *phase;  /* with bc_phase: the n starting phases, radians, finite */
  int n_phase;              /* with bc_phase: the entries in phase, must be n */
  tplvm_real phase_gamma;   /* with bc_phase: the phase RBF's gamma, > 0 and finite */
  tplvm_sparse_desc sparse; /* zero: exact GPs; else DTC, FITC or VFE (above) */
} tplvm_gplvm_desc;

enum { TPLVM_PHASE_NONE = 0, TPLVM_PHASE_COS = 1, TPLVM_PHASE_SIN = 2 };
/* Default kernel: theta1 = mean channel variance of the (centred/scaled) data, theta2 = 1
   (PCA latents have unit variance), theta3 = 100 / theta1 (noise 1% of the signal). */

/* Create a model *out (out) from desc (in; its arrays are copied): validates desc, copies and
   centres Y, initialises X (PCA, each latent dimension scaled to unit variance, or x_init),
   and allocates all its memory from ctx (N x N buffers for the objective and the posterior
   factor, more with dynamics and back-constraints; a sparse model's are M x N instead);
   objectives and fits reuse it.
   Return: TPLVM_OK, or with *out untouched and nothing left allocated: TOO_FEW_POINTS,
   INVALID_SIZE, INVALID_LATENT_DIM, INVALID_STRIDE, INVALID_FLAG, INVALID_VARIANCE
   (x_prior_precision, ll_sigma2), NOT_FINITE, DATA_RANGE, the kernels' codes, INVALID_BACKEND,
   the dynamics' codes (>>dynamics), INVALID_NEIGHBOURS, NO_DIMENSION, NOT_SYMMETRIC,
   INVALID_ENUM, PHASE_WITH_MATRIX, PHASE_LENGTH, INVALID_HYPERPARAMETER, the sparse
   description's INVALID_INDUCING, SPARSE_KERNEL, INVALID_JITTER, NOT_PD, OUT_OF_MEMORY. */
TPLVM_DEF tplvm_result tplvm_gplvm_create(const tplvm_context *ctx, const tplvm_gplvm_desc *desc,
                                          tplvm_gplvm **out);
/* Free the model with the allocator that made it. NULL is fine. */
TPLVM_DEF void tplvm_gplvm_destroy(tplvm_gplvm *model);

/* Length of the packed parameter vector: N*Q + n_params (+ M * n_dyn_params with learnt
   dynamics hyperparameters) (+ Q per learnt inducing input) (+ one bias per back-constrained
   dimension) (+ N with a learnt phase). */
TPLVM_DEF int tplvm_gplvm_num_params(const tplvm_gplvm *model);
/* Copy the model's current packed parameters into p (out, tplvm_gplvm_num_params entries).
   No allocation. */
TPLVM_DEF tplvm_result tplvm_gplvm_get_params(const tplvm_gplvm *model, tplvm_real *p);
/* Set the model's parameters from p (in, tplvm_gplvm_num_params entries) and refresh the
   posterior used by prediction. TPLVM_ERR_NOT_FINITE or TPLVM_ERR_NOT_PD (model unchanged) on
   failure. No allocation (the model's workspace). */
TPLVM_DEF tplvm_result tplvm_gplvm_set_params(tplvm_gplvm *model, const tplvm_real *p);

/* Value *f (out) and gradient grad (optional out, num_params entries) of the objective at
   packed parameters p (in, num_params entries).
   Does not change the model's parameters; uses the model's workspace: no allocation, not to be
   called on one model from two threads at once. TPLVM_ERR_NOT_PD when K(X,X) is not PD at p,
   TPLVM_ERR_NOT_FINITE for a non-finite p; *f and grad untouched then. */
TPLVM_DEF tplvm_result tplvm_gplvm_objective(tplvm_gplvm *model, const tplvm_real *p, tplvm_real *f,
                                             tplvm_real *grad);

/* Fit by L-BFGS on X and ln theta from the current parameters (PCA after create). The best
   point found is kept whatever the stop reason; report (optional) says why it stopped.
   param (optional: NULL defaults), progress and user (optional, passed to tplvm_lbfgs).
   Return: the optimiser's positive stop reason, or an error (model unchanged): TPLVM_ERR_NOT_PD
   when K is not positive definite at the starting point, OBJECTIVE_NOT_FINITE, a bad param
   field's code, INVALID_SIZE, OUT_OF_MEMORY. Allocates the packed vector and the L-BFGS
   workspace from the model's context for the call. */
TPLVM_DEF tplvm_result tplvm_gplvm_fit(tplvm_gplvm *model, const tplvm_lbfgs_param *param,
                                       tplvm_progress_fn progress, void *user,
                                       tplvm_lbfgs_info *report);

/* Save a model with everything it holds: the normalised data with its mean and scale, the
   latent points (or back-constraint weights), the pose kernel, dynamics (sequences,
   activities, kernels and options), the locally linear prior's neighbours and weights, the
   back-constraint matrices and phases, and the objective's options. A file of one version,
   sections and a checksum, as the runtime's (see >>runtime). *size gets the bytes needed; buf
   NULL: size only; TPLVM_ERR_BUFFER_TOO_SMALL when cap < *size. Allocates the packed
   parameter vector from the model's context for the call (OUT_OF_MEMORY). */
TPLVM_DEF tplvm_result tplvm_gplvm_save(const tplvm_gplvm *model, void *buf, size_t cap,
                                        size_t *size);
/* Load a model saved by tplvm_gplvm_save: checked as strictly as a runtime file (codes
   TPLVM_ERR_BAD_MAGIC, _TRUNCATED, _BAD_VERSION, _CHECKSUM, _CORRUPT, _OUT_OF_MEMORY), then
   rebuilt through tplvm_gplvm_create, so every part passes the same checks as a new model.
   With the same linear-algebra backend the loaded model's objective and gradient equal the
   saved model's bit for bit, and a fit from it equals a fit from the saved model.
   Memory: a model of N points needs N x N matrices (two, four with dynamics, one more per
   dimension back-constrained by a matrix) that the file, of size O(N (D + Q)), does not
   hold: a 320 KB file can describe a model of 6 GB. For files from elsewhere, read
   tplvm_gplvm_file_info's load_bytes first; the load allocates at most that. */
typedef struct tplvm_model_info {
  int n, d, q, n_activities, n_sequences; /* frames, data and latent dims, dynamics (0: none) */
  unsigned version;                       /* of the file */
  size_t load_bytes;                      /* tplvm_gplvm_load's peak; SIZE_MAX: would not fit */
} tplvm_model_info;
/* What a model file (buf, size bytes) holds into info (out): its header, sections, sizes and
   values checked as tplvm_gplvm_load reads them (same codes), without allocating; the checks
   tplvm_gplvm_create then makes of the model it describes are load's alone (a file can pass
   here and load as TPLVM_ERR_CORRUPT). No context (errors not logged). */
TPLVM_DEF tplvm_result tplvm_gplvm_file_info(const void *buf, size_t size, tplvm_model_info *info);
TPLVM_DEF tplvm_result tplvm_gplvm_load(const tplvm_context *ctx, const void *buf, size_t size,
                                        tplvm_gplvm **out);
#ifndef TPLVM_NO_STDIO
TPLVM_DEF tplvm_result tplvm_gplvm_save_file(const tplvm_gplvm *model, const char *path);
TPLVM_DEF tplvm_result tplvm_gplvm_load_file(const tplvm_context *ctx, const char *path,
                                             tplvm_gplvm **out);
#endif

/* Copy the N x Q latent positions into x (out, ldx >= Q, else INVALID_STRIDE) / the pose
   kernel (log hyperparameters included) into k (out). No allocation. */
TPLVM_DEF tplvm_result tplvm_gplvm_latent(const tplvm_gplvm *model, tplvm_real *x, size_t ldx);
TPLVM_DEF tplvm_result tplvm_gplvm_kernel(const tplvm_gplvm *model, tplvm_kernel *k);
/* The dynamics kernel of an activity into k (out): TPLVM_ERR_NO_DYNAMICS without dynamics,
   INVALID_ACTIVITY outside [0, M). No allocation. */
TPLVM_DEF tplvm_result tplvm_gplvm_dynamics_kernel(const tplvm_gplvm *model, int activity,
                                                   tplvm_kernel *k);
/* The inducing inputs of one GP of a sparse model: gp -1 the pose GP, 0 .. M-1 an activity's
   dynamics GP (TPLVM_ERR_INVALID_ACTIVITY otherwise, NO_DYNAMICS without dynamics). *m (out)
   gets their number (0: that GP is exact), z (optional out, *m x Q, ldz >= Q) the inputs.
   No allocation. */
TPLVM_DEF tplvm_result tplvm_gplvm_inducing(const tplvm_gplvm *model, int gp, int *m, tplvm_real *z,
                                            size_t ldz);
/* Data mean (d entries) and scale (d entries) that normalise Y: the model describes
   (Y - mean) / scale. The scale is each channel's std with scale_data (1 for a channel whose
   spread is rounding noise next to its mean), else 1; except that when the largest channel std
   lies outside [2^-256, 2^256] the 1s become one power of two near it, so that data at any
   scale fits like the same data at unit scale (multiplied by a power of two: bitwise).
   mean and scale (out) are each optional, not both. No allocation. */
TPLVM_DEF tplvm_result tplvm_gplvm_normalisation(const tplvm_gplvm *model, tplvm_real *mean,
                                                 tplvm_real *scale);

/* What a model is, as text (like GPy's print(model)): sizes, the data's normalisation, the
   pose kernel with its hyperparameters in natural units (variances, inverse widths, noise
   variances 1/theta), the objective's terms, the dynamics (activities, sequences, pairs,
   kernels, options), the locally linear prior and the back-constraints. Numbers with 6
   significant digits, whatever the locale. *size gets the bytes needed without the final
   NUL; buf NULL: size only; TPLVM_ERR_BUFFER_TOO_SMALL when cap < *size + 1. No allocation. */
TPLVM_DEF tplvm_result tplvm_gplvm_summary(const tplvm_gplvm *model, char *buf, size_t cap,
                                           size_t *size);

/* Posterior prediction at m latent points xs (m x Q):
     mean (optional, m x D, in data units: mean and scale restored) = k*^T K^-1 Y
     var  (optional, m entries, normalised units) = k(x*,x*) - k*^T K^-1 k*  [+ 1/theta3 noise
           when include_noise]; multiply by scale_d^2 for channel d in data units.
   A sparse model predicts from its inducing inputs (NOTES: sparse approximations).
   This is the variance map of the paper's Fig. 1(a) when evaluated over a grid. Allocates
   O(min(m,64) N + m D) scratch from the model's allocator. A mean or variance that is not
   finite (a model loaded from a file whose values overflow, a linear kernel far out) gives
   TPLVM_ERR_NOT_FINITE and leaves mean and var untouched. Also INVALID_SIZE (m < 1),
   INVALID_STRIDE (ldxs < Q, ldmean < D), INVALID_FLAG (include_noise not 0 or 1). */
TPLVM_DEF tplvm_result tplvm_gplvm_predict(const tplvm_gplvm *model, int m, const tplvm_real *xs,
                                           size_t ldxs, tplvm_real *mean, size_t ldmean,
                                           tplvm_real *var, int include_noise);

/* ============================================================================================
   >>infer    a fitted model's dynamics (prediction, mixture, simulation); missing data
   ============================================================================================ */

/* Explicit random state (xorshift64*); seed it, pass it, no hidden globals. */
typedef struct tplvm_rng {
  unsigned long long state;
} tplvm_rng;
TPLVM_DEF void tplvm_rng_seed(tplvm_rng *rng, unsigned long long seed);
/* Uniform in [0, 1) and standard normal draws. */
TPLVM_DEF tplvm_real tplvm_rng_uniform(tplvm_rng *rng);
TPLVM_DEF tplvm_real tplvm_rng_normal(tplvm_rng *rng);

/* One-step prediction of an activity's dynamics GP at count latent points x (count x Q):
   mean (optional, count x Q) of x_t+1 (the difference added back when the model uses
   differences) and variance (optional, count entries; isotropic, white noise included), at
   least one of them; x with ldx >= Q, mean with ldmean >= Q. Errors: NO_DYNAMICS,
   INVALID_ACTIVITY, INVALID_SIZE (count < 1), INVALID_STRIDE, NOT_FINITE (x), OUT_OF_MEMORY.
   Allocates scratch from the model's context for the call. */
TPLVM_DEF tplvm_result tplvm_gplvm_dynamics_predict(const tplvm_gplvm *model, int activity,
                                                    int count, const tplvm_real *x, size_t ldx,
                                                    tplvm_real *mean, size_t ldmean,
                                                    tplvm_real *var);

/* Mixture weights of the activities at latent point x (in, Q entries) into w (out, M
   entries), summing to one: w_a ~ (2 pi s_a^2(x))^(-Q/2), the rule the simulation and the
   runtime step use (NOTES: mixture weights). Errors: NO_DYNAMICS, NOT_FINITE (x),
   OUT_OF_MEMORY. Allocates scratch from the model's context for the call. */
TPLVM_DEF tplvm_result tplvm_gplvm_mixture_weights(const tplvm_gplvm *model, const tplvm_real *x,
                                                   tplvm_real *w);

/* Simulate steps transitions from x0 (Q entries): xs[0] = x0 and xs[t+1] follows the mixture
   of the activities' dynamics at xs[t]: its mean sum_a w_a mu_a(xs[t]) when rng is NULL, else
   a draw (an activity picked with probability w_a, then x ~ N(mu_a, v_a I) with v_a the full
   one-step variance of tplvm_gplvm_dynamics_predict). xs is
   (steps + 1) x Q (out, ld Q); weights (optional out, steps x M) records the w used at each
   step. Poses of a trajectory: tplvm_gplvm_predict on xs. Errors: NO_DYNAMICS, INVALID_SIZE
   (steps < 1), NOT_FINITE (x0, or a step that leaves the finite numbers), OUT_OF_MEMORY.
   Allocates O(N) scratch from the model's context once. */
TPLVM_DEF tplvm_result tplvm_gplvm_simulate(const tplvm_gplvm *model, const tplvm_real *x0,
                                            int steps, tplvm_rng *rng, tplvm_real *xs,
                                            tplvm_real *weights);

/* Latent points of T new frames from their observed channels (missing data).
   Objective per frame: the negative log predictive density of its observed channels under the
   pose GP, sum_obs (y_d - mu_d(x))^2 / (2 s^2(x)) + n_obs/2 ln s^2(x) (normalised units, white
   noise in s^2), plus the model's lambda/2 |x|^2 prior when it has one. With activity >= 0 (a
   model with dynamics) the frames are one sequence inferred jointly: the objective adds that
   activity's one-step term w sum_t |x_t+1 - mu_a(x_t)|^2 / (2 s_a^2(x_t)) + Q/2 ln s_a^2(x_t)
   (w = D/Q for a balanced model, else 1; no prior on the first frame); with -1 the frames are
   independent. */
typedef struct tplvm_infer_desc {
  int T;                          /* frames, >= 1 */
  const tplvm_real *y;            /* T x D, data units; NaN: missing (a frame needs one observed) */
  size_t ldy;                     /* >= D */
  int activity;                   /* >= 0: one sequence under that activity's dynamics; -1: none */
  const tplvm_real *x_start;      /* optional T x Q start (ld_start >= Q), tried with the others */
  size_t ld_start;                /* leading dimension of x_start, >= Q when it is given */
  const tplvm_lbfgs_param *param; /* NULL: defaults (1000 iterations at most) */
} tplvm_infer_desc;

/* The starts an inference weighs (the one with the lowest objective is optimised). */
typedef enum tplvm_infer_start {
  TPLVM_INFER_START_NEAREST, /* each frame at the nearest training point (GPmat's start) */
  TPLVM_INFER_START_FRAMES,  /* the frames inferred one by one from there (sequences only) */
  TPLVM_INFER_START_GIVEN,   /* desc->x_start */
  TPLVM_INFER_START_COUNT
} tplvm_infer_start;

typedef struct tplvm_infer_info {
  tplvm_lbfgs_info lbfgs;                      /* the run from the chosen start */
  tplvm_infer_start start;                     /* which start it was */
  tplvm_real f_start[TPLVM_INFER_START_COUNT]; /* objective at each start; NaN: not tried */
  tplvm_real f;                                /* the objective at x: never above f_start[start] */
} tplvm_infer_info;

/* Infer: score every start (NEAREST: the training point nearest in the frame's observed
   channels; f_start HUGE_VAL where the objective is not finite), then L-BFGS from the best.
   x (out, T x Q, ldx >= Q); y_full (out, optional, T x D, ldyf >= D): observed channels
   copied, missing ones the posterior mean at x; report (optional). Errors (outputs
   untouched): NULL_ARGUMENT, INVALID_SIZE (T < 1), INVALID_STRIDE, NO_DYNAMICS or
   INVALID_ACTIVITY, NOT_FINITE (Inf in y, NaN or Inf in x_start), NO_OBSERVED (a frame with
   every channel missing), an invalid param's code, OUT_OF_MEMORY. Returns the L-BFGS stop
   reason otherwise. Allocates O(T N) scratch once from the model's context. */
TPLVM_DEF tplvm_result tplvm_gplvm_infer_from(const tplvm_gplvm *model,
                                              const tplvm_infer_desc *desc, tplvm_real *x,
                                              size_t ldx, tplvm_real *y_full, size_t ldyf,
                                              tplvm_infer_info *report);
/* The inference objective (the one above) at latent points x (T x Q): its value into *f and,
   with grad (optional, T x Q, ld Q), its gradient. Errors as tplvm_gplvm_infer_from's, and
   NOT_FINITE when x or the objective is not finite. Allocates O(T N) scratch from the
   model's context for the call. */
TPLVM_DEF tplvm_result tplvm_gplvm_infer_objective(const tplvm_gplvm *model,
                                                   const tplvm_infer_desc *desc,
                                                   const tplvm_real *x, size_t ldx, tplvm_real *f,
                                                   tplvm_real *grad);
/* tplvm_gplvm_infer_from with a desc of T, y, ldy, activity and param (no caller's start)
   and only the final run's report: same outputs, returns and allocation. */
TPLVM_DEF tplvm_result tplvm_gplvm_infer(const tplvm_gplvm *model, int T, const tplvm_real *y,
                                         size_t ldy, int activity, const tplvm_lbfgs_param *param,
                                         tplvm_real *x, size_t ldx, tplvm_real *y_full, size_t ldyf,
                                         tplvm_lbfgs_info *report);

/* ============================================================================================
   >>motion   skeletons and motion: BVH and ASF/AMC files, motions from channels, kinematics
   One type holds a skeleton and its motion, whichever file it came from. Joints are stored
   depth first, parents before children; the motion is n_frames x n_channels, each joint's
   channels at first_channel in its own order. Angles are degrees, lengths the file's units.
   Forward kinematics, for joint j with parent p (for the root R_p = I, p_p = 0):
       R_j = R_p C_j E_j C_j^T          p_j = p_p + R_p (o_j + t_j)
   o_j the offset from the parent at rest, t_j the joint's position channels (0 without them),
   E_j the product of its rotation channels and C_j its axis frame: identity for BVH, the
   ASF `axis` for ASF. BVH composes rotation channels in listed order (E = R1 R2 R3, the first
   listed outermost); ASF applies the first listed dof first (rot_reversed: E = R3 R2 R1).
   Numbers are read and written by the library's own code, not strtod and printf, so a
   program's LC_NUMERIC (a decimal comma) changes nothing: reading is correctly rounded as
   the C locale's strtod, writing is its "%.17g" (tests/test_numtext.c checks both against
   the C library and under de_DE). Decimal numbers only: hex floats, inf and nan are
   malformed (ASF limits take inf). Malformed input returns TPLVM_ERR_PARSE with the line and
   reason in *err. Memory at its peak, for an input of s bytes (tested with a counting
   allocator, tests/test_membound.c): BVH 4 s + 520 KiB, ASF 32 s + 16 KiB, AMC 8 s + 32 KiB
   + the skeleton's copy; the *_load_file forms s + 1 more (they read the file whole).
   Functions given a motion check its skeleton first (parents before children, channels laid
   out in joint order, offsets within 1e300, finite axes; else TPLVM_ERR_INVALID_SKELETON), so
   hand-made skeletons are safe to pass.
   ============================================================================================ */

#define TPLVM_MAX_JOINTS 1024
#define TPLVM_JOINT_NAME 64

typedef enum tplvm_channel {
  TPLVM_CH_XPOS,
  TPLVM_CH_YPOS,
  TPLVM_CH_ZPOS,
  TPLVM_CH_XROT,
  TPLVM_CH_YROT,
  TPLVM_CH_ZROT,
  TPLVM_CH_COUNT
} tplvm_channel;

typedef struct tplvm_joint {
  char name[TPLVM_JOINT_NAME];
  int parent;               /* -1 for the root */
  double offset[3];         /* o_j: from the parent joint, in the parent's rest frame */
  int n_channels;           /* 0..6 */
  tplvm_channel channel[6]; /* in data order */
  int first_channel;        /* index of its first channel in a motion row */
  int rot_reversed;         /* 0: E = R1 R2 R3 in listed order (BVH); 1: E = R3 R2 R1 (ASF) */
  double axis[9];           /* C_j, row-major; identity for BVH */
  double limits[6][2];      /* ASF limits of each channel (min, max); 0 0 when none given */
  int has_end;              /* 1: an End Site follows (BVH), or a leaf bone's tip (ASF) */
  double end_offset[3];
} tplvm_joint;

typedef struct tplvm_motion {
  tplvm_context ctx; /* the allocator that made it */
  int n_joints, n_channels, n_frames;
  double frame_time;      /* seconds per frame (ASF/AMC: 1/120 unless told otherwise) */
  double length_unit;     /* ASF :units length (lengths are stored as in the file); 1 BVH */
  double metres_per_unit; /* metres per unit, 0: unknown; ASF: 0.0254 / length (CMU inches) */
  tplvm_joint *joints;    /* n_joints */
  double *motion;         /* n_frames x n_channels */
} tplvm_motion;

typedef struct tplvm_parse_info {
  int line;         /* 1-based line of the problem, 0 if none */
  const char *what; /* a static description ("" with TPLVM_NO_STRINGS) */
} tplvm_parse_info;

/* Free a motion with the allocator that made it. NULL is fine. */
TPLVM_DEF void tplvm_motion_destroy(tplvm_motion *motion);
/* Index of the joint called name, or -1. */
TPLVM_DEF int tplvm_motion_find_joint(const tplvm_motion *motion, const char *name);

/* Parse len bytes of BVH text (in; need not be zero-terminated) into a new motion *out (out,
   allocated from ctx; untouched on failure). err (optional) gets the line and reason of a
   TPLVM_ERR_PARSE. Also TPLVM_ERR_JOINT_NAME (a name not whole or not unique),
   OUT_OF_MEMORY. */
TPLVM_DEF tplvm_result tplvm_bvh_load(const tplvm_context *ctx, const char *text, size_t len,
                                      tplvm_motion **out, tplvm_parse_info *err);
/* Acclaim skeleton (ASF): :units (length, angle deg or rad), :root (order, axis, position,
   orientation), :bonedata (id, name, direction, length, axis with its order, dof, limits),
   :hierarchy. The result has the skeleton and no frames; one joint per bone plus the root, in
   depth-first order; a bone's joint sits at its start, so its offset is its parent bone's
   direction x length; leaf bones get their tip as end site. Angles become degrees; limits
   keep the file's values (+-HUGE_VAL for inf). Every bone needs name, direction and length
   (axis defaults to 0 0 0 XYZ); bodymass and cofmass are skipped, other unknown keywords,
   dof l, names of 64 characters or more and more than TPLVM_MAX_JOINTS - 1 bones are parse
   errors. Translation dofs (tx ty tz) are applied in the parent's rest frame, not along the
   bone's axis frame (CMU files have none). The result's motion buffer is allocated (empty).
   Returns TPLVM_OK, TPLVM_ERR_PARSE (err, optional, says where) or OUT_OF_MEMORY; *out (out)
   is allocated from ctx, untouched on failure. */
TPLVM_DEF tplvm_result tplvm_asf_load(const tplvm_context *ctx, const char *text, size_t len,
                                      tplvm_motion **out, tplvm_parse_info *err);
/* Acclaim motion (AMC) for the skeleton of an ASF: frames numbered from 1 in order, each
   naming every bone with dof once, values in dof order. The result is a copy of the skeleton
   with the frames (frame_time 1/120 s, CMU's rate). Values are degrees unless a :RADIANS
   header says otherwise (whatever the ASF's unit); bones without dof may appear with no
   values; names are case sensitive. A skeleton that is not one tplvm_asf_load could make
   returns TPLVM_ERR_INVALID_SIZE or TPLVM_ERR_NULL_ARGUMENT, one with two joints of one name
   TPLVM_ERR_JOINT_NAME. Else TPLVM_ERR_PARSE (err, optional) or OUT_OF_MEMORY; *out (out) is
   allocated from ctx, untouched on failure. */
TPLVM_DEF tplvm_result tplvm_amc_load(const tplvm_context *ctx, const tplvm_motion *skeleton,
                                      const char *text, size_t len, tplvm_motion **out,
                                      tplvm_parse_info *err);
/* Channel layouts for the BVH writer. PORTABLE (the default, 0) is the form animation tools
   import (Blender's importer among them): a CHANNELS line on every joint, the root with
   Xposition Yposition Zposition and three rotations, every other joint three rotations
   (preceded by three positions when it has any position channel). Missing channels are
   written as 0: a joint's own rotations keep their order and the missing axes follow, so
   E = R1 R2 R3 and forward kinematics are unchanged. Importers take position channels as
   the whole local position, so a joint with them gets OFFSET 0 and positions o + t. Names
   must be unique and free of quotes and backslashes (TPLVM_ERR_JOINT_NAME). A joint that
   repeats an axis, rotation or position, cannot be padded (TPLVM_ERR_REPEATED_AXIS;
   tplvm_motion_to_bvh converts it).
   OWN_CHANNELS writes the skeleton's channels as they are, which tools may refuse. */
enum { TPLVM_BVH_PORTABLE = 0, TPLVM_BVH_OWN_CHANNELS = 1 };

/* Write BVH text (tab-indented hierarchy, %.17g numbers whatever the locale, so reading it
   back gives the same motion, padded channels aside) with flags (TPLVM_BVH_*, else
   TPLVM_ERR_INVALID_ENUM). Joints are written depth first and frame values follow that order
   whatever the skeleton's storage order. *size gets the bytes needed; buf NULL: size only;
   TPLVM_ERR_BUFFER_TOO_SMALL when cap < *size. Refused: a motion whose joints have an axis
   frame or reversed order (ASF: TPLVM_ERR_NOT_BVH_READY; convert it with tplvm_motion_to_bvh
   first), a joint name BVH cannot carry (TPLVM_ERR_JOINT_NAME), a repeated axis (PORTABLE:
   TPLVM_ERR_REPEATED_AXIS), nesting deeper than 256 (TPLVM_ERR_TOO_DEEP), a malformed
   skeleton (TPLVM_ERR_INVALID_SKELETON). No allocation. */
TPLVM_DEF tplvm_result tplvm_bvh_save(const tplvm_motion *bvh, unsigned flags, char *buf,
                                      size_t cap, size_t *size);
/* File forms (NAMES): as the memory forms, plus TPLVM_ERR_IO. _load_file reads the file
   whole into a buffer from ctx (s + 1 bytes); bvh_save_file builds the text in one buffer
   from the motion's context. */
#ifndef TPLVM_NO_STDIO
TPLVM_DEF tplvm_result tplvm_bvh_load_file(const tplvm_context *ctx, const char *path,
                                           tplvm_motion **out, tplvm_parse_info *err);
TPLVM_DEF tplvm_result tplvm_bvh_save_file(const tplvm_motion *bvh, unsigned flags,
                                           const char *path);
TPLVM_DEF tplvm_result tplvm_asf_load_file(const tplvm_context *ctx, const char *path,
                                           tplvm_motion **out, tplvm_parse_info *err);
TPLVM_DEF tplvm_result tplvm_amc_load_file(const tplvm_context *ctx, const tplvm_motion *skeleton,
                                           const char *path, tplvm_motion **out,
                                           tplvm_parse_info *err);
#endif

/* Length units of tplvm_motion_to_bvh: KEEP the motion's own, or METRES / CENTIMETRES (which
   need metres_per_unit, else TPLVM_ERR_UNKNOWN_UNIT). */
typedef enum tplvm_length_unit {
  TPLVM_UNIT_KEEP = 0,
  TPLVM_UNIT_METRES,
  TPLVM_UNIT_CENTIMETRES,
  TPLVM_UNIT_COUNT
} tplvm_length_unit;

/* A copy in BVH's conventions: joints with an axis frame, ASF order or a repeated rotation
   axis get their position channels then Zrotation Yrotation Xrotation (E = Rz Ry Rx) with
   angles continuous along the motion, giving the same world rotations and positions in every
   frame. Offsets, end sites and position channels are scaled to unit; converted, the copy's
   length_unit is 1 and its metres_per_unit says what that unit is (1 or 0.01). *out (out) is
   allocated from ctx. Errors: INVALID_ENUM (unit), UNKNOWN_UNIT, INVALID_SKELETON,
   OUT_OF_MEMORY. */
TPLVM_DEF tplvm_result tplvm_motion_to_bvh(const tplvm_context *ctx, const tplvm_motion *motion,
                                           tplvm_length_unit unit, tplvm_motion **out);

/* A motion *out (out, allocated from ctx) with a copy of the skeleton of `skeleton` and T >= 1
   frames of channels (in, T x n_channels, ldc >= n_channels, finite), for writing with
   tplvm_bvh_save. Errors: INVALID_SIZE, INVALID_STRIDE, NOT_FINITE, INVALID_FRAME_TIME
   (frame_time must be > 0, finite), INVALID_SKELETON, OUT_OF_MEMORY. */
TPLVM_DEF tplvm_result tplvm_motion_create(const tplvm_context *ctx, const tplvm_motion *skeleton,
                                           int T, const tplvm_real *channels, size_t ldc,
                                           double frame_time, tplvm_motion **out);

/* Forward kinematics of one frame (in, n_channels finite values): world positions pos (out,
   n_joints x 3) and rotations rot (out, n_joints x 9, row-major R_j), both required.
   Errors: INVALID_SKELETON, NOT_FINITE. No allocation. */
TPLVM_DEF tplvm_result tplvm_fk(const tplvm_motion *skeleton, const tplvm_real *frame,
                                tplvm_real *pos, tplvm_real *rot);
/* World position of joint j's end site (its tip) given pos and rot from tplvm_fk.
   end (out, 3). TPLVM_ERR_NO_SUCH_JOINT when j is out of range or has none;
   INVALID_SKELETON. No allocation. */
TPLVM_DEF tplvm_result tplvm_fk_end(const tplvm_motion *skeleton, const tplvm_real *pos,
                                    const tplvm_real *rot, int j, tplvm_real *end);
/* Jacobian of the world positions of n_sel joints (sel) with respect to the channels at a
   frame, given that frame's pos and rot from tplvm_fk: J is (3 n_sel) x n_channels (ld ldj),
   rows x, y, z of sel[0] first; per degree for rotation channels, per length unit for
   position channels. Errors: INVALID_SIZE (n_sel < 1), NO_SUCH_JOINT (sel), INVALID_STRIDE
   (ldj < n_channels), NOT_FINITE (frame), INVALID_SKELETON. No allocation. */
TPLVM_DEF tplvm_result tplvm_fk_jacobian(const tplvm_motion *skeleton, const tplvm_real *frame,
                                         const tplvm_real *pos, const tplvm_real *rot, int n_sel,
                                         const int *sel, tplvm_real *jac, size_t ldj);

/* ============================================================================================
   >>features feature vectors for learning, one per frame, and back to joint channels
   ============================================================================================ */

/* Feature vectors for learning (one per frame) and back to channels.
   Heading-invariant (the default): the root's 3 position and 3 rotation channels become
     [d_fwd, d_side, height, d_heading, tilt_1, tilt_2, tilt_3]
   with R_root = R_up(heading) R_tilt (heading: the yaw of the root's forward axis, the axis
   after `up` in x, y, z order), tilt_* the root's own rotation channels for R_tilt (the Euler
   angles of C^T R_tilt C in the root's composition order; for BVH, R_tilt's angles in the
   channel order), d_heading = heading_t - heading_t-1 wrapped to (-180, 180], and
   (d_fwd, d_side) the horizontal root displacement since the previous frame, in the previous
   frame's heading frame. The
   first frame repeats the second's differences. Every other rotation channel is unwrapped
   along each motion (no jumps of 360 degrees). Kept channels follow in channel order; dropped
   ones come back as their training mean. Then, unless no_normalise, each feature has its
   training mean subtracted and is divided by its standard deviation (1 for a constant one). */
typedef enum tplvm_up_axis { TPLVM_UP_Y = 0, TPLVM_UP_Z, TPLVM_UP_X, TPLVM_UP_COUNT } tplvm_up_axis;

typedef struct tplvm_features_desc {
  tplvm_up_axis up;          /* default TPLVM_UP_Y (BVH, CMU ASF) */
  int absolute_root;         /* 1: root channels kept as they are; default 0 */
  const unsigned char *drop; /* n_channels 0/1 flags, 1: leave out (not the root's); NULL */
  int no_normalise;          /* 1: features in channel units; default 0 */
} tplvm_features_desc;

typedef struct tplvm_features tplvm_features;

/* Where the root is at a frame: horizontal position (the `up` component is ignored) and
   heading in degrees. */
typedef struct tplvm_root_state {
  tplvm_real position[3];
  tplvm_real heading;
} tplvm_root_state;

/* Build the mapping *out (out, allocated from ctx) from desc (in, required) for n_motions >= 1
   motions of one skeleton (TPLVM_ERR_SKELETON_MISMATCH if their joints or channels differ),
   computing the normalisation over all their frames. Also INVALID_ENUM (up), INVALID_FLAG,
   INVALID_DROP, ROOT_CHANNELS, INVALID_SIZE, INVALID_SKELETON, NOT_FINITE, OUT_OF_MEMORY. */
TPLVM_DEF tplvm_result tplvm_features_create(const tplvm_context *ctx,
                                             const tplvm_features_desc *desc, int n_motions,
                                             const tplvm_motion *const *motions,
                                             tplvm_features **out);
/* Free a mapping with the allocator that made it. NULL is fine. */
TPLVM_DEF void tplvm_features_destroy(tplvm_features *f);
/* Number of features per frame (0 for NULL). */
TPLVM_DEF int tplvm_features_dim(const tplvm_features *f);
/* Mean and scale (out, dim entries each) of each feature: feature = (raw - mean) / scale.
   No allocation. */
TPLVM_DEF tplvm_result tplvm_features_normalisation(const tplvm_features *f, tplvm_real *mean,
                                                    tplvm_real *scale);
/* Save the mapping (its channel layout, root description and normalisation; the skeleton's
   joints are not kept: a runtime file can carry them) to a checksummed file of its own, and
   load it back, checked like the other tplvm files (TPLVM_ERR_BAD_MAGIC, _TRUNCATED,
   _BAD_VERSION, _CHECKSUM, _CORRUPT, _OUT_OF_MEMORY). A loaded mapping encodes and decodes
   bit for bit as the saved one (loading takes at most 2 s + 1 KiB for s bytes, from ctx).
   save: *size gets the bytes needed; buf NULL: size only; TPLVM_ERR_BUFFER_TOO_SMALL when
   cap < *size; no allocation. File forms as in >>motion. */
TPLVM_DEF tplvm_result tplvm_features_save(const tplvm_features *f, void *buf, size_t cap,
                                           size_t *size);
TPLVM_DEF tplvm_result tplvm_features_load(const tplvm_context *ctx, const void *buf, size_t size,
                                           tplvm_features **out);
#ifndef TPLVM_NO_STDIO
TPLVM_DEF tplvm_result tplvm_features_save_file(const tplvm_features *f, const char *path);
TPLVM_DEF tplvm_result tplvm_features_load_file(const tplvm_context *ctx, const char *path,
                                                tplvm_features **out);
#endif
/* Features of every frame of a motion m (in) into y (out, n_frames x dim, ldy >= dim).
   Errors: SKELETON_MISMATCH, INVALID_STRIDE, INVALID_SIZE (no frames). No allocation. */
TPLVM_DEF tplvm_result tplvm_features_encode(const tplvm_features *f, const tplvm_motion *m,
                                             tplvm_real *y, size_t ldy);
/* The root state of a motion at a frame, the start a decode needs to give the motion back.
   TPLVM_ERR_ROOT_CHANNELS for absolute_root features, INVALID_SIZE for a frame outside
   [0, n_frames), SKELETON_MISMATCH. No allocation. */
TPLVM_DEF tplvm_result tplvm_features_root_state(const tplvm_features *f, const tplvm_motion *m,
                                                 int frame, tplvm_root_state *state);
/* Channels of T frames (T x n_channels, ld ldc) from their features, the root starting at
   start (NULL: at the origin, heading 0). Root Euler angles are chosen continuous along the
   sequence. y (in, T x dim, ldy >= dim). Errors: INVALID_SIZE (T < 1), INVALID_STRIDE,
   NOT_FINITE (start). No allocation. */
TPLVM_DEF tplvm_result tplvm_features_decode(const tplvm_features *f, int T, const tplvm_real *y,
                                             size_t ldy, const tplvm_root_state *start,
                                             tplvm_real *channels, size_t ldc);

/* ============================================================================================
   >>animate  character animation from sparse constraints (paper Sec. 5.2, Eqs. 10-12)
   Given a model with dynamics fitted on feature vectors (tplvm_features_encode) and joint
   positions wanted at some frames, find the MAP sequence of T states (y_t, x_t) and the root's
   start (horizontal position and heading), batch over the whole sequence:
     min  L_pose + L_dyn + L_smooth   subject to  f(y_psi(k)) = u_k  for every constraint k
     L_pose   = sum_t [ |z_t - mu(x_t)|^2 / (2 s^2(x_t)) + D/2 ln s^2(x_t) ]   (Eq. 11)
     L_dyn    = sum_t [ |x_t+1 - mu_a(x_t)|^2 / (2 s_a^2(x_t)) + Q/2 ln s_a^2(x_t) ]
     L_smooth = 1/sigma_s^2 sum_t sum_j (z_t+1,j - z_t,j)^2 / sigma_j^2
   z_t the frame's features in the model's normalised units, mu and s^2 the pose GP's
   prediction, mu_a and s_a^2 the one-step prediction of the chosen activity's dynamics,
   sigma_j^2 the training variance of feature j, f the forward kinematics of the decoded
   frame (root integrated from the start along the
   sequence). Solved by an augmented Lagrangian from the best of several starts (NOTES:
   animation solve).
   ============================================================================================ */

typedef struct tplvm_constraint {
  int frame;            /* 0 .. T-1 (else TPLVM_ERR_INVALID_CONSTRAINT, as every field) */
  int joint;            /* joint index in the skeleton */
  int end_site;         /* 1: the joint's end site (its tip) rather than the joint */
  tplvm_real target[3]; /* world position, skeleton units */
} tplvm_constraint;

/* Zero-initialise, then set model, features, skeleton, T and the constraints. */
typedef struct tplvm_animate_desc {
  const tplvm_gplvm *model;       /* with dynamics, fitted on features of this mapping */
  const tplvm_features *features; /* heading-invariant (not absolute_root) */
  const tplvm_motion *skeleton;   /* the skeleton the features were made for */
  int T;                          /* frames to make, >= 2 */
  int activity;                   /* whose dynamics give L_dyn; default 0; [0, M) */
  int n_constraints;              /* >= 1 */
  const tplvm_constraint *constraints;
  tplvm_real units_per_metre;     /* skeleton length units in a metre; 0 means 1; >= 0 */
  tplvm_real tolerance;           /* largest residual allowed, skeleton units; 0: 1 mm; >= 0 */
  tplvm_real smooth_sigma2;       /* sigma_s^2 of L_smooth; 0 means 1; >= 0 */
  int max_rounds;                 /* augmented-Lagrangian rounds; 0 means 15; >= 0 */
  int max_starts;                 /* training points simulated from; 0: every one; >= 0 */
  const tplvm_lbfgs_param *param; /* each round's optimiser; NULL: defaults, 500 iterations */
  tplvm_progress_fn progress;     /* optional, each round's; nonzero stops (TPLVM_CANCELLED) */
  void *user;                     /* passed to progress */
} tplvm_animate_desc;

typedef struct tplvm_animate_info {
  tplvm_real max_residual;            /* largest |f(y) - u| at the result, skeleton units */
  tplvm_real l_pose, l_dyn, l_smooth; /* the objective's terms at the result */
  int rounds, evaluations;
  int start_frame;           /* the training frame the chosen start begins at */
  int start_window;          /* 1: a window of training frames; 0: a simulation */
  tplvm_real start_residual; /* its largest residual after the rigid placement */
} tplvm_animate_info;

/* Solve for the sequence: y (out, T x D features, ld ldy; decode with tplvm_features_decode
   and *start), x (optional out, T x Q latent points), start (out, the root at frame 0),
   report (optional). Returns TPLVM_OK when every residual is within the tolerance,
   TPLVM_STOP_RESIDUAL when the rounds ran out first (the best round is returned all the
   same), TPLVM_CANCELLED when progress asked to stop (likewise), or an error with the outputs
   untouched: TPLVM_ERR_NO_DYNAMICS, TPLVM_ERR_INVALID_CONSTRAINT, TPLVM_ERR_SKELETON_MISMATCH
   (features of another skeleton, or a dimension other than the model's),
   TPLVM_ERR_ROOT_CHANNELS (absolute-root features), INVALID_SKELETON, INVALID_SIZE (T < 2 or
   above 2^24, no constraint), INVALID_ACTIVITY, INVALID_ANIMATE_SCALE, INVALID_COUNT,
   INVALID_STRIDE, a bad param field's code, OUT_OF_MEMORY (a constraint's end_site neither
   0 nor 1 is INVALID_CONSTRAINT). Allocates from the model's context its workspace once,
   and for each simulated start the scratch of tplvm_gplvm_simulate and tplvm_gplvm_predict:
   1 + 2S allocations for S simulated starts (max_starts, or every training point). */
TPLVM_DEF tplvm_result tplvm_animate(const tplvm_animate_desc *desc, tplvm_real *y, size_t ldy,
                                     tplvm_real *x, size_t ldx, tplvm_root_state *start,
                                     tplvm_animate_info *report);

/* The objective tplvm_animate minimises, at packed v = [Y (T x D features, row-major), X
   (T x Q), start (horizontal position along the axis after up, then the next, then heading in
   degrees)]: L_pose + L_dyn + L_smooth + mu/2 sum_k |r_k|^2 (multipliers zero), its value in
   *f and, when grad is not NULL, its gradient. For comparing terms and checking gradients.
   Errors: desc's as tplvm_animate's, INVALID_PENALTY (mu < 0 or not finite), NOT_FINITE (v);
   allocates scratch from the model's context for the call. */
TPLVM_DEF tplvm_result tplvm_animate_objective(const tplvm_animate_desc *desc, const tplvm_real *v,
                                               tplvm_real mu, tplvm_real *f, tplvm_real *grad);

/* ============================================================================================
   >>runtime  what an engine loads: the fitted dynamics and pose GP, stepped every frame
   A runtime model holds what stepping needs after training: the latent points, K^-1 Y of the
   pose GP, each activity's dynamics inputs, K_a^-1 Z_a and its mixture subset (of a sparse
   model: the inducing inputs and the sparse posterior's weights instead), the start
   states (the first latent point of every training sequence, each activity's mean) and,
   optionally, what drives a skeleton from the file alone: the feature mapping, the skeleton,
   the frame time and the activities' names. It is immutable once made: many characters step
   on one runtime, from any number of threads at once, each with a small state of its own
   (tplvm_runtime_state, in the caller's memory: O(D) doubles, whatever N). Stepping allocates
   nothing. Saved to one versioned, checksummed little-endian file (tplvm_runtime_save);
   the loader checks magic, version, every size, range and value and the checksum, never reads
   out of bounds, allocates nothing before the file is known to be sound (then at most
   3 s + 32 KiB for a file of s bytes; tplvm_runtime_load_file s + 1 more), and gives each
   failure its code. Files of version 1 (before start
   states and skeletons) still load.
   ============================================================================================ */

#define TPLVM_NAME_MAX 32 /* bytes of an activity name, its terminating zero included */

typedef struct tplvm_runtime tplvm_runtime;
typedef struct tplvm_runtime_state tplvm_runtime_state;

/* Optional parts of a runtime: zero-initialise, set what you have. */
typedef struct tplvm_runtime_desc {
  const tplvm_features *features;    /* the mapping the model's data came from (dim = D) */
  const tplvm_motion *skeleton;      /* its skeleton (needs features); frames not kept */
  tplvm_real frame_time;             /* seconds per frame; 0: the skeleton's, or unknown */
  const char *const *activity_names; /* M names shorter than TPLVM_NAME_MAX; NULL: none */
} tplvm_runtime_desc;

typedef struct tplvm_runtime_info {
  int n, d, q, n_activities, n_sequences; /* pose basis (training points, or a sparse model's
                                             inducing inputs), data and latent dims, starts */
  int has_features, has_skeleton;         /* 1 when the runtime carries them */
  int n_joints, n_channels; /* the skeleton's joints, the mapping's channels; 0 without */
  tplvm_real frame_time;    /* seconds per frame, 0 when unknown */
  size_t state_bytes;       /* tplvm_runtime_state_size */
} tplvm_runtime_info;

/* Runtime of a fitted model with dynamics (TPLVM_ERR_NO_DYNAMICS otherwise); desc may be NULL.
   Errors: a skeleton without features (TPLVM_ERR_NO_FEATURES), features of another dimension
   or a skeleton they do not describe (TPLVM_ERR_SKELETON_MISMATCH), a bad frame time or name
   (TPLVM_ERR_INVALID_FRAME_TIME, TPLVM_ERR_INVALID_NAME), OUT_OF_MEMORY. *out (out) is
   allocated from ctx, with copies of features and skeleton; untouched on failure. */
TPLVM_DEF tplvm_result tplvm_runtime_create(const tplvm_context *ctx, const tplvm_gplvm *model,
                                            const tplvm_runtime_desc *desc, tplvm_runtime **out);
/* tplvm_runtime_create with no optional parts: same returns and allocation. */
TPLVM_DEF tplvm_result tplvm_runtime_from_model(const tplvm_context *ctx, const tplvm_gplvm *model,
                                                tplvm_runtime **out);
/* Free a runtime with the allocator that made it. NULL is fine. */
TPLVM_DEF void tplvm_runtime_destroy(tplvm_runtime *rt);
/* Serialise into buf (capacity cap bytes). *size gets the bytes needed; with buf NULL only the
   size is computed; TPLVM_ERR_BUFFER_TOO_SMALL when cap < *size. No allocation. */
TPLVM_DEF tplvm_result tplvm_runtime_save(const tplvm_runtime *rt, void *buf, size_t cap,
                                          size_t *size);
/* Load from size bytes at buf: TPLVM_ERR_BAD_MAGIC, _TRUNCATED, _BAD_VERSION, _CHECKSUM,
   _CORRUPT (sizes or values out of range) or _OUT_OF_MEMORY; *out untouched on failure.
   Allocates *out from ctx (at most 3 s + 32 KiB). File forms as in >>motion. */
TPLVM_DEF tplvm_result tplvm_runtime_load(const tplvm_context *ctx, const void *buf, size_t size,
                                          tplvm_runtime **out);
#ifndef TPLVM_NO_STDIO
TPLVM_DEF tplvm_result tplvm_runtime_save_file(const tplvm_runtime *rt, const char *path);
TPLVM_DEF tplvm_result tplvm_runtime_load_file(const tplvm_context *ctx, const char *path,
                                               tplvm_runtime **out);
#endif
/* The pose GP's basis N (training points; a sparse model's inducing inputs); q, d, m (optional)
   get Q, D and the number of activities. */
TPLVM_DEF int tplvm_runtime_dims(const tplvm_runtime *rt, int *q, int *d, int *m);
/* Everything tplvm_runtime_info holds, into info (out). No allocation. */
TPLVM_DEF tplvm_result tplvm_runtime_query(const tplvm_runtime *rt, tplvm_runtime_info *info);
/* The activity's name ("" when none was given), NULL for an index out of range. */
TPLVM_DEF const char *tplvm_runtime_activity_name(const tplvm_runtime *rt, int activity);
/* The runtime's own feature mapping and skeleton (NULL when it has none), for decoding and
   for writing what characters did (tplvm_motion_create, tplvm_bvh_save_file). */
TPLVM_DEF const tplvm_features *tplvm_runtime_features(const tplvm_runtime *rt);
TPLVM_DEF const tplvm_motion *tplvm_runtime_skeleton(const tplvm_runtime *rt);
/* A start latent point (Q) for an activity: the first point of its training sequence number
   sequence (0, 1, ... in file order; TPLVM_ERR_INVALID_SEQUENCE past the last), or with
   sequence -1 the mean of the activity's training points, into x (out). INVALID_ACTIVITY
   outside [0, M). No allocation. */
TPLVM_DEF tplvm_result tplvm_runtime_start_state(const tplvm_runtime *rt, int activity,
                                                 int sequence, tplvm_real *x);

/* Bytes of one character's state: O(D) doubles, independent of N (the latent point, weights,
   the pose features and a spare row, two sets of channels, kernel rows for 64 columns at a
   time), plus 64 bytes of alignment. */
TPLVM_DEF size_t tplvm_runtime_state_size(const tplvm_runtime *rt);
/* Lay a state out in size bytes at mem (any alignment; TPLVM_ERR_BUFFER_TOO_SMALL below
   tplvm_runtime_state_size). It starts at activity 0's mean, the root at the origin, frame
   0 the pose there; *out (out) points into mem. No allocation; the memory stays the
   caller's (no destroy). A state belongs to the runtime it was made for (every function
   given it returns TPLVM_ERR_STATE_MISMATCH with another). */
TPLVM_DEF tplvm_result tplvm_runtime_state_init(const tplvm_runtime *rt, void *mem, size_t size,
                                                tplvm_runtime_state **out);
/* Restart a character at latent point x (Q) with its root at root (NULL: the origin, heading
   0); its frame 0 is the pose there. NOT_FINITE (x, root), STATE_MISMATCH. No allocation. */
TPLVM_DEF tplvm_result tplvm_runtime_state_start(const tplvm_runtime *rt, tplvm_runtime_state *st,
                                                 const tplvm_real *x, const tplvm_root_state *root);
/* One frame: x <- sum_a w_a mu_a(x), the mixture mean of the activities' dynamics (weights as
   tplvm_gplvm_mixture_weights), the pose GP's mean there and, with a feature mapping, its
   joint channels with the root carried on from the previous frame. No allocation;
   O(N (Q + D)) for the means (N the basis: training points, or a sparse model's inducing
   inputs) and O(M 64^2) for the weights. TPLVM_ERR_NOT_FINITE (the state
   unchanged) if the step leaves the finite numbers; STATE_MISMATCH. */
TPLVM_DEF tplvm_result tplvm_runtime_advance(const tplvm_runtime *rt, tplvm_runtime_state *st);
/* The state's frame, each output optional: latent point (Q), the weights of the step that led
   there (M; uniform after a start), pose features (D, the model's data units), joint channels
   (n_channels; TPLVM_ERR_NO_FEATURES without a mapping) and the root. STATE_MISMATCH.
   No allocation. */
TPLVM_DEF tplvm_result tplvm_runtime_state_frame(const tplvm_runtime *rt,
                                                 const tplvm_runtime_state *st, tplvm_real *x,
                                                 tplvm_real *weights, tplvm_real *features,
                                                 tplvm_real *channels, tplvm_root_state *root);
/* World positions (n_joints x 3) and rotations (n_joints x 9) of the state's frame
   (TPLVM_ERR_NO_SKELETON without one; STATE_MISMATCH). No allocation. */
TPLVM_DEF tplvm_result tplvm_runtime_state_fk(const tplvm_runtime *rt,
                                              const tplvm_runtime_state *st, tplvm_real *pos,
                                              tplvm_real *rot);
/* Stateless forms for callers that keep latent points themselves; st is scratch only (its
   frame is left alone). step: x_next (Q) from x, weights (optional, M), pose (optional, D) at
   x_next. pose: the pose GP's mean at x. TPLVM_ERR_NOT_FINITE, outputs untouched, when a
   result leaves the finite numbers; STATE_MISMATCH. No allocation. */
TPLVM_DEF tplvm_result tplvm_runtime_step(const tplvm_runtime *rt, tplvm_runtime_state *st,
                                          const tplvm_real *x, tplvm_real *x_next,
                                          tplvm_real *weights, tplvm_real *pose);
TPLVM_DEF tplvm_result tplvm_runtime_pose(const tplvm_runtime *rt, tplvm_runtime_state *st,
                                          const tplvm_real *x, tplvm_real *pose);

/* ============================================================================================
   >>notes    the longer explanations that the API's one-line comments point to
   ============================================================================================ */

/* transition covariances (tplvm_cov_type; paper Sec. 4.1, Eq. 6)
     TRANSITION is Eq. 6 literally: 1 - delta_jl exp(-beta (t_j - t_l)^2) does not depend on
     i, so C_jj = 0 for every transition frame j and SUM moves every point's neighbourhood (not
     only the transition frames') towards the transition frames.
     TRANSITION_CENTRED reads Eq. 6 as a distance centred at i like Eq. 4:
     kappa_ii - kappa_ij - kappa_il + kappa_jl, kappa_ab = exp(-beta (t_a - t_b)^2) when a and
     b are in the same set, else 0. C_jj(i) is then ~0 for i's set partners, 1 for a
     non-member neighbour of a transition frame i, and the term is 0 on the neighbourhoods of
     frames outside every set (their weights keep the other terms').

   LLE regulariser (tplvm_lle_weights, reg = r)
     The weights solve (C + (r/K + 1e-14) tr(C) I) w = 1 (by pivoted elimination, as a
     transition term need not keep C positive definite; when tr(C) <= 0, K max|C_jl| stands in
     for tr(C)) and are rescaled to sum to one. r is the regulariser (default 1e-3, needed when
     K exceeds the feature dimension or C is singular); the fixed 1e-14 tr(C) keeps r = 0
     solvable. scikit-learn's LocallyLinearEmbedding adds reg tr(C): its reg is r = K reg
     here, the two then differing by the fixed 1e-14 tr(C) alone (1e-11 of the default's
     regularisation).

   back-constraints (tplvm_gplvm_desc.bc_k; paper Eq. 3, Sec. 4.2)
     Latent dimension c becomes a kernel regression of fixed inputs,
     x_ic = sum_m a_cm k_c(i, m) + a_c0. bc_k is an array of q pointers to n x n symmetric
     matrices k_c (copied; a NULL entry: a free dimension), for instance tplvm_kernel_matrix of
     an RBF on Y, or of an RBF on cos or on sin of the phase (the cylinder of Sec. 4.2), or
     tplvm_transition_similarity (Eq. 9), added or multiplied element-wise (Sec. 4.3); for
     transitions, K_Y o tplvm_transition_gate + K_trans (K_Y + K_trans alone cannot move
     transition frames together: transition gate, below). The optimiser then works on a_c and
     a_c0 instead of x_c; they start at the least-squares fit to the PCA (or x_init) column.
     Refused: a matrix that is not symmetric (TPLVM_ERR_NOT_SYMMETRIC, beyond 1e-12 of its
     largest entry, as the gradient uses K_c = K_c^T) or not finite (TPLVM_ERR_NOT_FINITE); a
     bc_k of NULL entries only, without a phase dimension (TPLVM_ERR_NO_DIMENSION).
     Cost: each dimension's matrix is N x N, and O(N^2) per evaluation. For large N (a sparse
     model), bc_cols = s makes every bc_k matrix n x s, the kernel against s chosen frames:
     x_ic = sum_m<s k_c(i, m) a_cm + a_c0, O(N s) memory and time; the latent block's entries
     (i >= s, c) of such a dimension are unused (gradient 0), and a_c starts at the ridge least
     squares (K_c^T K_c + eps I) a_c = K_c^T (x_c - a_c0). Not with a learnt phase (its
     kernels are n x n; TPLVM_ERR_INVALID_BC_COLS, also outside [0, n] or without bc_k).

   learnable phase (tplvm_gplvm_desc.bc_phase, phase, n_phase, phase_gamma)
     Beyond the paper, whose footnote 4 leaves it open. bc_phase is an array of q entries,
     TPLVM_PHASE_NONE, TPLVM_PHASE_COS or TPLVM_PHASE_SIN (else TPLVM_ERR_INVALID_ENUM). A
     dimension marked COS (SIN) is back-constrained, as in Sec. 4.2, by the RBF
       k(i, m) = exp(-phase_gamma/2 (cos phi_i - cos phi_m)^2)     (sin for SIN)
     of a per-frame phase phi that is optimised with the model: phase (n entries, radians) is
     its start, and the packed vector gets n more entries at its end, phi_1 .. phi_n, after the
     biases. Its bc_k entry must be NULL (TPLVM_ERR_PHASE_WITH_MATRIX); phase_gamma > 0 and
     finite (TPLVM_ERR_INVALID_HYPERPARAMETER); n_phase, the number of entries in phase, must
     be n (TPLVM_ERR_PHASE_LENGTH otherwise, before phase is read); a bc_phase marking no
     dimension is TPLVM_ERR_NO_DIMENSION.

   transition gate (tplvm_transition_gate)
     In a sum K_Y + K_trans (Sec. 4.3) two frames i, j of one transition set have equal K_trans
     rows, so x_i - x_j = (K_Y row i - K_Y row j) a whatever Eq. 9 adds: the transition term
     cannot bring them together. With K = K_Y o G + K_trans (o: element-wise product) the pose
     part vanishes at the transition frames, their latent positions come from K_trans alone,
     and the frames of one set share a position whichever activity they belong to (up to the
     tails of the other sets' RBFs, e^(-gamma/2 d^2) at distance d). G = v v^T, v = 1 - w, so
     K_Y o G = diag(v) K_Y diag(v) stays positive semi-definite.

   noise floor (tplvm_dynamics_desc.noise_floor)
     MAP fits of the dynamics terms let the dynamics noise collapse (its variance falls towards
     0 and the one-step predictions become overconfident: on real motion 2e-8 from a start of
     1e-2), which makes sequence inference under the dynamics ill-posed. The floor guards
     against it: for each WHITE leaf of a learnt dynamics kernel with precision theta above
     1/floor, the objective adds k/2 (ln theta + ln floor)^2 with k = 10 w Q max(1, pairs of
     the activity), w the dynamics terms' weight (D/Q when balanced, else 1): a stiff one-sided
     prior, as stiff against the weighted terms as against plain ones (the variance settles
     within a few percent of the floor when the data push it down). noise_floor 0 means 1e-3;
     < 0, no floor (plain MAP, as GPmat); not finite, TPLVM_ERR_INVALID_FLOOR.

   mixture weights (tplvm_gplvm_mixture_weights, simulation, runtime step)
     Paper Sec. 4.4 leaves the rule open. Each activity's one-step predictive density is
     evaluated at its own mean, w_a ~ (2 pi s_a^2(x))^(-Q/2), normalised: an activity whose
     training states lie near x predicts with small variance and dominates. Far from all data
     the weights reflect each activity's kernel rather than proximity (an RBF-only kernel
     tends to its prior variance; a linear term keeps the variance its data leave along the
     linear trend), so they need not even out. s_a^2 is the predictive variance of the
     activity's dynamics GP restricted to at most 64 of its pairs' inputs, the pairs
     floor(k n_a / 64) in frame order (so a frame costs O(64^2) whatever N); of a sparse
     activity, of its inducing inputs likewise.

   sparse approximations (tplvm_gplvm_desc.sparse)
     A GP term D/2 ln|K| + 1/2 tr(K^-1 Y Y^T) on N inputs X (the pose term with Y; an
     activity's dynamics term with its outputs and weight w) is replaced, with inducing inputs
     Z (M x Q), the white-free part k_f of the kernel and its noise s^2 = 1/theta of the WHITE
     leaf, by the same expression in C = Q_ff + Lambda:
       Q_ff = K_fu K_uu^-1 K_uf,  K_uu = k_f(Z, Z) + eps I,  K_uf = k_f(Z, X)
       DTC   Lambda = s^2 I
       FITC  Lambda = s^2 I + diag(K_ff - Q_ff)
       VFE   Lambda = s^2 I, and the objective adds D/(2 s^2) tr(K_ff - Q_ff)   (Titsias 2009)
     (the negative of each method's log marginal likelihood, or of the bound). eps = jitter
     times mean diag k_f(Z, Z), part of the model (its gradient included). Evaluated without
     an N x N matrix: V = L_uu^-1 K_uf, A = I + V Lambda^-1 V^T, ln|C| = ln|A| + ln|Lambda|,
     C^-1 = Lambda^-1 - Lambda^-1 V^T A^-1 V Lambda^-1 (Woodbury). With M = N, Z = X and no
     jitter, DTC and FITC are the exact term and VFE's trace vanishes. Prediction at x*:
     mean k_f(x*, Z) A_u^-1 K_uf Lambda^-1 Y, variance k(x*,x*) - k*^T (K_uu^-1 - A_u^-1) k*,
     A_u = K_uu + K_uf Lambda^-1 K_fu; a runtime of the model steps on Z: O(M) per frame.
     Inducing inputs start at latent points evenly spaced in row order (the pose GP) or at
     evenly spaced pair inputs (each activity) and are learnt unless fix_inducing (then they
     stay where they start; GPmat's fixInducing instead ties them to latent points that move).
     FITC's diag(K_ff - Q_ff) is taken as 0 where rounding leaves it below. A sparse
     activity's mixture weights use at most 64 of its inducing inputs, its noise floor still
     counts its pairs. Other libraries, as ours = minus their log marginal (or bound):
       GPmat gp/fgplvm approx 'dtc' = DTC (no trace term), 'dtcvar' = VFE, 'fitc' = FITC; its
         beta (a precision) = our WHITE theta; its kernel's own 'white' is not ours (it adds
         to K_uu and K_ff's diagonal, not to K_uf): compare {rbf, bias} + beta with
         SUM(SUM(RBF, BIAS), WHITE). Set include_constants = 1, no_hyper_prior = 1, with
         dynamics no_first_prior = 1 (its GP-LVM: x_prior_precision = 1).
       GPy SparseGPLVM / SparseGPRegression (VarDTC) = VFE, FITC inference = FITC;
         Gaussian_noise.variance = 1/theta; its normaliser is off: no_centre = 1, with
         include_constants = 1 and no_hyper_prior = 1.
       Both add an absolute jitter (1e-6, GPy's VarDTC 1e-8) that is not differentiated and
       pick random inducing subsets: compare at jitter < 0 and the same given z.

   animation solve (tplvm_animate)
     The constraints are enforced by an augmented Lagrangian: rounds of L-BFGS on the
     objective + sum_k lambda_k.r_k + mu/2 sum_k |r_k|^2, the multipliers updated and mu raised
     (x10 when the largest residual has not fallen by 4; at most 1e10 / size^2, size the
     skeleton's reach) until every residual |r_k| is at most the tolerance. The round with the
     smallest largest residual is returned. Start (as in the paper): the model is simulated
     (mixture mean) for T frames from training latent points; besides, every window of T
     consecutive training frames (poses and latent points) is a candidate. Each is rigidly
     placed (heading and horizontal shift, in closed form) to best fit the constraints, and
     the closest one starts the optimisation. */

#ifdef __cplusplus
}
#endif
#endif /* TPLVM_H_INCLUDED */

/* ============================================================================================
   Implementation. Stop here if you only want the API.
   ============================================================================================ */
#ifdef TPLVM_IMPLEMENTATION
#ifndef TPLVM_IMPLEMENTATION_INCLUDED
#define TPLVM_IMPLEMENTATION_INCLUDED

#if defined(TPLVM_MALLOC) != defined(TPLVM_FREE)
#error "tplvm: define both TPLVM_MALLOC and TPLVM_FREE, or neither"
#endif
#ifndef TPLVM_MALLOC
#include <stdlib.h>
#define TPLVM_MALLOC(sz, ctx) ((void)(ctx), malloc(sz))
#define TPLVM_FREE(p, ctx) ((void)(ctx), free(p))
#endif
#ifndef TPLVM_ASSERT
#include <assert.h>
#define TPLVM_ASSERT(x) assert(x)
#endif
#ifdef TPLVM_REAL
#error "tplvm: TPLVM_REAL is not supported; tplvm_real is always double"
#endif

#include <math.h>
#include <string.h>
#include <stdint.h>
#include <stdlib.h> /* malloc, free (TPLVM_MALLOC, TPLVM_FREE) */
#include <float.h>

#if !defined(TPLVM_NO_SIMD) && defined(__AVX512F__)
#define TPLVM__SIMD_AVX512 1
#elif !defined(TPLVM_NO_SIMD) && defined(__AVX2__) && defined(__FMA__)
#define TPLVM__SIMD_AVX2 1
#endif
#if defined(TPLVM__SIMD_AVX512) || defined(TPLVM__SIMD_AVX2)
#include <immintrin.h>
#endif

#ifdef TPLVM_USE_OPENBLAS
#include <cblas.h>
#ifdef __cplusplus
extern "C" {
#endif
void dpotrf_(const char *uplo, const int *n, double *a, const int *lda, int *info);
void dpotri_(const char *uplo, const int *n, double *a, const int *lda, int *info);
#ifdef __cplusplus
}
#endif
#endif

#if defined(__GNUC__) || defined(__clang__)
#define TPLVM__RESTRICT __restrict
#define TPLVM__INLINE static __inline
#elif defined(_MSC_VER)
#define TPLVM__RESTRICT __restrict
#define TPLVM__INLINE static __inline
#else
#define TPLVM__RESTRICT
#define TPLVM__INLINE static
#endif

/* ============================================================================================
   >>impl-types
   ============================================================================================ */

TPLVM_DEF const char *tplvm_result_string(tplvm_result r) {
#ifdef TPLVM_NO_STRINGS
  (void)r;
  return "";
#else
  switch (r) {
#define TPLVM__CASE(name, value, text) \
  case name: \
    return text;
    TPLVM__RESULTS(TPLVM__CASE)
#undef TPLVM__CASE
    default: return "unknown result";
  }
#endif
}

TPLVM_DEF const char *tplvm_version(void) { return TPLVM_VERSION_STRING; }

static void *tplvm__alloc(const tplvm_context *c, size_t size) {
  if (size == 0) size = 1;
  if (c && c->allocator.alloc_fn) return c->allocator.alloc_fn(size, c->allocator.user_data);
  return TPLVM_MALLOC(size, c ? c->allocator.user_data : NULL);
}

static void tplvm__free(const tplvm_context *c, void *p) {
  if (!p) return;
  if (c && c->allocator.alloc_fn) {
    if (c->allocator.free_fn) c->allocator.free_fn(p, c->allocator.user_data);
    return;
  }
  TPLVM_FREE(p, c ? c->allocator.user_data : NULL);
}

static tplvm_result tplvm__log(const tplvm_context *c, tplvm_log_level level, tplvm_result code,
                               const char *message, int line) {
  if (c && c->logger.func) {
#ifdef TPLVM_NO_STRINGS
    (void)message;
    c->logger.func(level, code, NULL, line, c->logger.user_data);
#else
    c->logger.func(level, code, message, line, c->logger.user_data);
#endif
  }
  return code;
}
#define TPLVM__FAIL(ctx, code, msg) tplvm__log((ctx), TPLVM_LOG_ERROR, (code), (msg), __LINE__)
/* An object's context, or none for a NULL object. */
#define TPLVM__CTX(obj) ((obj) ? &(obj)->ctx : (const tplvm_context *)NULL)

/* The same with the index of the item at fault appended to the message ("... frame 12"). */
static tplvm_result tplvm__log_item(const tplvm_context *c, tplvm_result code, const char *message,
                                    long item, int line) {
#ifndef TPLVM_NO_STRINGS
  char buf[160], dig[24];
  size_t n = 0, k = 0;
  unsigned long u = item < 0 ? 0ul - (unsigned long)item : (unsigned long)item;
  if (!c || !c->logger.func) return code;
  while (message[n] && n < sizeof buf - 26) {
    buf[n] = message[n];
    ++n;
  }
  buf[n++] = ' ';
  if (item < 0) buf[n++] = '-';
  do {
    dig[k++] = (char)('0' + (int)(u % 10u));
    u /= 10u;
  } while (u);
  while (k) buf[n++] = dig[--k];
  buf[n] = 0;
  return tplvm__log(c, TPLVM_LOG_ERROR, code, buf, line);
#else
  (void)item;
  return tplvm__log(c, TPLVM_LOG_ERROR, code, message, line);
#endif
}
#define TPLVM__FAILI(ctx, code, msg, item) \
  tplvm__log_item((ctx), (code), (msg), (long)(item), __LINE__)

static int tplvm__flag_ok(int v) { return v == 0 || v == 1; }

/* ---- the pthreads pool behind a tplvm_parallel (TPLVM_PTHREADS) ---- */
#ifdef TPLVM_PTHREADS
#include <pthread.h>

typedef struct tplvm__pool {
  tplvm_context ctx;
  pthread_mutex_t mu;
  pthread_cond_t go, done;
  pthread_t th[64];
  int n_workers, quit;
  unsigned long gen;  /* bumped for each job */
  tplvm_task_fn task; /* the job: tasks [0, n_tasks), handed out by next */
  void *arg;
  int n_tasks, next, finished;
} tplvm__pool;

/* Take and run tasks of the current job until none is left (mutex held on entry and exit). */
static void tplvm__pool_drain(tplvm__pool *P) {
  while (P->next < P->n_tasks) {
    int t = P->next++;
    pthread_mutex_unlock(&P->mu);
    P->task(P->arg, t);
    pthread_mutex_lock(&P->mu);
    if (++P->finished == P->n_tasks) pthread_cond_broadcast(&P->done);
  }
}

static void *tplvm__pool_worker(void *arg) {
  tplvm__pool *P = (tplvm__pool *)arg;
  unsigned long seen = 0;
  pthread_mutex_lock(&P->mu);
  for (;;) {
    while (!P->quit && P->gen == seen) pthread_cond_wait(&P->go, &P->mu);
    if (P->quit) break;
    seen = P->gen;
    tplvm__pool_drain(P);
  }
  pthread_mutex_unlock(&P->mu);
  return NULL;
}

static void tplvm__pool_run(tplvm_task_fn task, void *arg, int n_tasks, void *user) {
  tplvm__pool *P = (tplvm__pool *)user;
  pthread_mutex_lock(&P->mu);
  P->task = task;
  P->arg = arg;
  P->n_tasks = n_tasks;
  P->next = P->finished = 0;
  P->gen++;
  pthread_cond_broadcast(&P->go);
  tplvm__pool_drain(P); /* the caller works too */
  while (P->finished < P->n_tasks) pthread_cond_wait(&P->done, &P->mu);
  pthread_mutex_unlock(&P->mu);
}

static void tplvm__pool_stop(tplvm__pool *P, int started) {
  int i;
  pthread_mutex_lock(&P->mu);
  P->quit = 1;
  pthread_cond_broadcast(&P->go);
  pthread_mutex_unlock(&P->mu);
  for (i = 0; i < started; ++i) pthread_join(P->th[i], NULL);
  pthread_cond_destroy(&P->done);
  pthread_cond_destroy(&P->go);
  pthread_mutex_destroy(&P->mu);
}

TPLVM_DEF tplvm_result tplvm_pthreads_create(const tplvm_context *ctx, int n_threads,
                                             tplvm_parallel *out) {
  tplvm__pool *P;
  int i;
  if (!out) return TPLVM__FAIL(ctx, TPLVM_ERR_NULL_ARGUMENT, "pthreads_create: out NULL");
  if (n_threads < 1 || n_threads > 64)
    return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_SIZE, "pthreads_create: n_threads");
  P = (tplvm__pool *)tplvm__alloc(ctx, sizeof *P);
  if (!P) return TPLVM__FAIL(ctx, TPLVM_ERR_OUT_OF_MEMORY, "pthreads_create: pool");
  memset(P, 0, sizeof *P);
  if (ctx) P->ctx = *ctx;
  P->ctx.parallel.run = NULL; /* the pool's own context never recurses into it */
  if (pthread_mutex_init(&P->mu, NULL) || pthread_cond_init(&P->go, NULL) ||
      pthread_cond_init(&P->done, NULL)) {
    tplvm__free(ctx, P);
    return TPLVM__FAIL(ctx, TPLVM_ERR_OUT_OF_MEMORY, "pthreads_create: mutex");
  }
  for (i = 0; i < n_threads - 1; ++i)
    if (pthread_create(&P->th[i], NULL, tplvm__pool_worker, P)) {
      tplvm__pool_stop(P, i);
      tplvm__free(ctx, P);
      return TPLVM__FAIL(ctx, TPLVM_ERR_OUT_OF_MEMORY, "pthreads_create: thread");
    }
  P->n_workers = n_threads - 1;
  out->run = tplvm__pool_run;
  out->user_data = P;
  out->n_threads = n_threads;
  return TPLVM_OK;
}

TPLVM_DEF void tplvm_pthreads_destroy(tplvm_parallel *p) {
  tplvm__pool *P;
  tplvm_context ctx;
  if (!p || !p->user_data || p->run != tplvm__pool_run) return;
  P = (tplvm__pool *)p->user_data;
  ctx = P->ctx;
  tplvm__pool_stop(P, P->n_workers);
  tplvm__free(&ctx, P);
  memset(p, 0, sizeof *p);
}
#endif

/* a * b * c doubles fit in size_t bytes */
static int tplvm__size_ok(size_t a, size_t b, size_t c) {
  size_t lim = (size_t)-1 / sizeof(double);
  if (a && b > lim / a) return 0;
  if (a * b != 0 && c > lim / (a * b)) return 0;
  return 1;
}

static int tplvm__all_finite(const double *v, size_t n) {
  size_t i;
  double acc = 0.0;
  for (i = 0; i < n; ++i) acc += v[i] * 0.0; /* NaN or Inf turns the sum into NaN */
  return acc == 0.0;
}

static int tplvm__all_finite_2d(const double *v, int rows, int cols, size_t ld) {
  int i;
  for (i = 0; i < rows; ++i)
    if (!tplvm__all_finite(v + (size_t)i * ld, (size_t)cols)) return 0;
  return 1;
}

static double *tplvm__align64(void *p) {
  uintptr_t u = (uintptr_t)p;
  u = (u + 63u) & ~(uintptr_t)63u;
  return (double *)u;
}

/* One list lays a block out: walked with base NULL it only counts the doubles (the size to
   allocate), walked again with the block it hands out the arrays, so size and layout cannot
   disagree. */
typedef struct tplvm__carve {
  double *base;
  size_t at;
} tplvm__carve;
static double *tplvm__take(tplvm__carve *c, size_t n) {
  double *p = c->base ? c->base + c->at : NULL;
  c->at += n;
  return p;
}
/* n doubles on a 64-byte boundary (8 doubles of slack counted) */
static double *tplvm__take64(tplvm__carve *c, size_t n) {
  double *p = c->base ? tplvm__align64(c->base + c->at) : NULL;
  c->at += n + 8u;
  return p;
}
/* n ints, in whole doubles */
static int *tplvm__take_ints(tplvm__carve *c, size_t n) {
  return (int *)(void *)tplvm__take(c, (n + 1) / 2);
}

/* ---- binary files ----
   Every tplvm file is little-endian: an 8-byte magic, a u32 version, sections, then a u64
   FNV-1a checksum of every byte before it. A section is a u32 tag, a u64 length and that many
   bytes. One layout function per section describes it for writing and for reading alike, so
   the two cannot drift apart. Reading runs the layout twice: a dry pass that checks every
   bound, range and value and skips the arrays (their destinations are NULL), so nothing is
   allocated for a file that is not sound and what is allocated is bounded by its size; then,
   once the object is allocated with the sizes read, a pass that stores. */
typedef struct tplvm__io {
  unsigned char *w;       /* writing: the output, NULL to count bytes only */
  const unsigned char *r; /* reading: the input */
  size_t at, size;        /* position; bytes of input when reading */
  int reading;
  tplvm_result err; /* reading: the first failure (TRUNCATED or CORRUPT) */
} tplvm__io;

static void tplvm__io_writer(tplvm__io *io, void *buf) {
  memset(io, 0, sizeof *io);
  io->w = (unsigned char *)buf;
}
static void tplvm__io_reader(tplvm__io *io, const void *buf, size_t size) {
  memset(io, 0, sizeof *io);
  io->r = (const unsigned char *)buf;
  io->size = size;
  io->reading = 1;
}
static int tplvm__io_bad(tplvm__io *io, tplvm_result code) {
  if (io->err == TPLVM_OK) io->err = code;
  return 0;
}
/* Reading: n more bytes are there (else TRUNCATED, and the position goes to the end). */
static int tplvm__io_has(tplvm__io *io, size_t n) {
  if (io->err != TPLVM_OK) return 0;
  if (io->size - io->at < n) {
    io->at = io->size;
    return tplvm__io_bad(io, TPLVM_ERR_TRUNCATED);
  }
  return 1;
}
/* n raw bytes; reading into NULL skips them. */
static void tplvm__io_bytes(tplvm__io *io, void *p, size_t n) {
  if (io->reading) {
    if (!tplvm__io_has(io, n)) return;
    if (p) memcpy(p, io->r + io->at, n);
  } else if (io->w && n) {
    memcpy(io->w + io->at, p, n);
  }
  io->at += n;
}
static void tplvm__io_u64(tplvm__io *io, unsigned long long *v) {
  unsigned char b[8];
  int i;
  if (!io->reading)
    for (i = 0; i < 8; ++i) b[i] = (unsigned char)(*v >> (8 * i));
  tplvm__io_bytes(io, b, 8);
  if (io->reading) {
    *v = 0;
    if (io->err == TPLVM_OK)
      for (i = 0; i < 8; ++i) *v |= (unsigned long long)b[i] << (8 * i);
  }
}
static void tplvm__io_u32(tplvm__io *io, unsigned *v) {
  unsigned char b[4];
  int i;
  if (!io->reading)
    for (i = 0; i < 4; ++i) b[i] = (unsigned char)(*v >> (8 * i));
  tplvm__io_bytes(io, b, 4);
  if (io->reading) {
    *v = 0;
    if (io->err == TPLVM_OK)
      for (i = 0; i < 4; ++i) *v |= (unsigned)b[i] << (8 * i);
  }
}
/* An int stored as a signed 32-bit value; reading checks lo <= v <= hi (else CORRUPT). */
static void tplvm__io_int(tplvm__io *io, int *v, int lo, int hi) {
  unsigned u = (unsigned)*v;
  long long s;
  tplvm__io_u32(io, &u);
  if (!io->reading) return;
  s = u >= 0x80000000u ? (long long)u - 0x100000000ll : (long long)u;
  *v = 0;
  if (io->err != TPLVM_OK) return;
  if (s < lo || s > hi) {
    tplvm__io_bad(io, TPLVM_ERR_CORRUPT);
    return;
  }
  *v = (int)s;
}
/* n ints, each checked as tplvm__io_int; reading into NULL checks and skips. */
static void tplvm__io_ints(tplvm__io *io, int *v, size_t n, int lo, int hi) {
  size_t i;
  int t;
  if (io->reading && (n > io->size / 4 || !tplvm__io_has(io, 4 * n))) {
    tplvm__io_bad(io, TPLVM_ERR_TRUNCATED);
    return;
  }
  for (i = 0; i < n; ++i) {
    t = v ? v[i] : 0;
    tplvm__io_int(io, &t, lo, hi);
    if (v) v[i] = t;
  }
}
/* n bytes each at most hi (a small enum or flag); reading into NULL checks and skips. */
static void tplvm__io_small(tplvm__io *io, unsigned char *v, size_t n, unsigned hi) {
  size_t i;
  if (!io->reading) {
    tplvm__io_bytes(io, v, n);
    return;
  }
  if (!tplvm__io_has(io, n)) return;
  for (i = 0; i < n; ++i)
    if (io->r[io->at + i] > hi) {
      tplvm__io_bad(io, TPLVM_ERR_CORRUPT);
      return;
    }
  tplvm__io_bytes(io, v, n);
}
/* n doubles (bit patterns). Reading checks each is finite (with finite), or at least not NaN,
   else CORRUPT; into NULL it checks and skips. */
static void tplvm__io_f64s(tplvm__io *io, double *v, size_t n, int finite) {
  size_t i;
  if (io->reading && (n > io->size / 8 || !tplvm__io_has(io, 8 * n))) {
    tplvm__io_bad(io, TPLVM_ERR_TRUNCATED);
    return;
  }
  for (i = 0; i < n; ++i) {
    unsigned long long b = 0;
    double d = 0.0;
    if (!io->reading) memcpy(&b, &v[i], 8);
    tplvm__io_u64(io, &b);
    if (!io->reading) continue;
    memcpy(&d, &b, 8);
    if (finite ? !(fabs(d) <= DBL_MAX) : d != d) {
      tplvm__io_bad(io, TPLVM_ERR_CORRUPT);
      return;
    }
    if (v) v[i] = d;
  }
}
/* One double, always stored; reading checks lo <= v <= hi. */
static void tplvm__io_real(tplvm__io *io, double *v, double lo, double hi) {
  double t = *v;
  tplvm__io_f64s(io, &t, 1, 1);
  if (!io->reading) return;
  *v = 0.0;
  if (io->err == TPLVM_OK && !(t >= lo && t <= hi))
    tplvm__io_bad(io, TPLVM_ERR_CORRUPT);
  else if (io->err == TPLVM_OK)
    *v = t;
}
/* A string of fewer than cap bytes with no NUL: u32 length, then the bytes; always stored. */
static void tplvm__io_str(tplvm__io *io, char *s, size_t cap) {
  unsigned n = io->reading ? 0u : (unsigned)strlen(s);
  tplvm__io_u32(io, &n);
  if (io->reading) {
    s[0] = 0;
    if (io->err != TPLVM_OK) return;
    if (n >= cap) {
      tplvm__io_bad(io, TPLVM_ERR_CORRUPT);
      return;
    }
  }
  tplvm__io_bytes(io, s, n);
  if (io->reading && io->err == TPLVM_OK) {
    s[n] = 0;
    if (strlen(s) != n) tplvm__io_bad(io, TPLVM_ERR_CORRUPT);
  }
}

typedef void (*tplvm__io_body)(tplvm__io *io, void *obj);

#define TPLVM__TAG(a, b, c, d) \
  ((unsigned)(a) | ((unsigned)(b) << 8) | ((unsigned)(c) << 16) | ((unsigned)(d) << 24))

/* Writing: a section of tag with the body, its length counted first. */
static void tplvm__io_put_section(tplvm__io *io, unsigned tag, tplvm__io_body body, void *obj) {
  tplvm__io count;
  unsigned long long len;
  tplvm__io_writer(&count, NULL);
  body(&count, obj);
  len = (unsigned long long)count.at;
  tplvm__io_u32(io, &tag);
  tplvm__io_u64(io, &len);
  if (io->w) {
    tplvm__io sub;
    tplvm__io_writer(&sub, io->w + io->at);
    body(&sub, obj);
  }
  io->at += (size_t)len;
}

/* Reading: the next section's tag and its bytes as a reader of their own. */
static int tplvm__io_get_section(tplvm__io *io, unsigned *tag, tplvm__io *sub) {
  unsigned long long len = 0;
  tplvm__io_u32(io, tag);
  tplvm__io_u64(io, &len);
  if (io->err != TPLVM_OK) return 0;
  if (len > (unsigned long long)(io->size - io->at)) return tplvm__io_bad(io, TPLVM_ERR_TRUNCATED);
  tplvm__io_reader(sub, io->r + io->at, (size_t)len);
  io->at += (size_t)len;
  return 1;
}

/* Reading: every section up to the end into sec[k] by its tag (tags[0..n), each at most once,
   tags[0] required and first); sections of other tags are skipped. TRUNCATED or CORRUPT. */
static tplvm_result tplvm__io_sections(tplvm__io *io, const unsigned *tags, int n, tplvm__io *sec,
                                       int *have) {
  tplvm__io cur;
  unsigned tag = 0;
  int k;
  for (k = 0; k < n; ++k) have[k] = 0;
  while (io->at < io->size) {
    if (!tplvm__io_get_section(io, &tag, &cur)) return io->err;
    for (k = 0; k < n && tags[k] != tag; ++k) {}
    if (k == n) continue; /* a section this version does not know */
    if (have[k] || (k > 0 && !have[0])) return TPLVM_ERR_CORRUPT;
    have[k] = 1;
    sec[k] = cur;
  }
  return have[0] ? TPLVM_OK : TPLVM_ERR_CORRUPT;
}

/* A section body read in full (a dry pass when obj's arrays are NULL): it must use every byte. */
static tplvm_result tplvm__io_run(tplvm__io *sub, tplvm__io_body body, void *obj) {
  tplvm__io s = *sub;
  body(&s, obj);
  if (s.err == TPLVM_OK && s.at != s.size) s.err = TPLVM_ERR_CORRUPT;
  return s.err;
}

static unsigned long long tplvm__fnv1a(const unsigned char *p, size_t n) {
  unsigned long long h = 0xCBF29CE484222325ull;
  size_t i;
  for (i = 0; i < n; ++i) h = (h ^ p[i]) * 0x100000001B3ull;
  return h;
}

/* Writing: the checksum of everything so far. */
static void tplvm__io_put_checksum(tplvm__io *io) {
  unsigned long long h = io->w ? tplvm__fnv1a(io->w, io->at) : 0;
  tplvm__io_u64(io, &h);
}

/* Reading: magic, version in [1, max_version] into *version, checksum; the reader is left on
   the first section with the checksum cut off. Codes: BAD_MAGIC, TRUNCATED, BAD_VERSION,
   CHECKSUM (TRUNCATED instead when, from version sectioned_from on, a section runs past the
   end: a file cut short). */
static tplvm_result tplvm__io_open(tplvm__io *io, const void *buf, size_t size,
                                   const unsigned char *magic, unsigned max_version,
                                   unsigned sectioned_from, unsigned *version) {
  unsigned long long stored = 0;
  tplvm__io tail;
  if (size < 8) return size && memcmp(buf, magic, size) ? TPLVM_ERR_BAD_MAGIC : TPLVM_ERR_TRUNCATED;
  if (memcmp(buf, magic, 8)) return TPLVM_ERR_BAD_MAGIC;
  tplvm__io_reader(io, buf, size);
  io->at = 8;
  tplvm__io_u32(io, version);
  if (io->err != TPLVM_OK) return io->err;
  if (*version < 1 || *version > max_version) return TPLVM_ERR_BAD_VERSION;
  if (size < 20) return TPLVM_ERR_TRUNCATED;
  tplvm__io_reader(&tail, buf, size);
  tail.at = size - 8;
  tplvm__io_u64(&tail, &stored);
  if (stored != tplvm__fnv1a(io->r, size - 8)) { /* cut short, or changed? */
    if (*version >= sectioned_from) {            /* cut short when a section runs past the end */
      tplvm__io walk, sec;
      unsigned tag;
      tplvm__io_reader(&walk, buf, size - 8); /* the sections must end where the sum starts */
      walk.at = 12;
      while (walk.at < walk.size && tplvm__io_get_section(&walk, &tag, &sec)) {}
      if (walk.err == TPLVM_ERR_TRUNCATED) return TPLVM_ERR_TRUNCATED;
    }
    return TPLVM_ERR_CHECKSUM;
  }
  io->size = size - 8;
  return TPLVM_OK;
}

/* Writing: magic and version. */
static void tplvm__io_put_head(tplvm__io *io, const unsigned char *magic, unsigned version) {
  tplvm__io_bytes(io, (void *)(uintptr_t)magic, 8);
  tplvm__io_u32(io, &version);
}

/* Serialise with a writer function into buf (cap bytes): *size the bytes needed; buf NULL:
   size only. */
typedef void (*tplvm__io_file)(tplvm__io *io, const void *obj);
static tplvm_result tplvm__io_save(tplvm__io_file fn, const void *obj, void *buf, size_t cap,
                                   size_t *size) {
  tplvm__io io;
  tplvm__io_writer(&io, NULL);
  fn(&io, obj);
  *size = io.at;
  if (!buf) return TPLVM_OK;
  if (cap < io.at) return TPLVM_ERR_BUFFER_TOO_SMALL;
  tplvm__io_writer(&io, buf);
  fn(&io, obj);
  return TPLVM_OK;
}

#ifndef TPLVM_NO_STDIO
#include <stdio.h>
/* The whole file in a buffer from ctx (one byte more than its length; the caller frees it).
   TPLVM_ERR_IO or TPLVM_ERR_OUT_OF_MEMORY, *buf NULL then. Every *_load_file uses it. */
static tplvm_result tplvm__read_file(const tplvm_context *ctx, const char *path, char **buf,
                                     size_t *len) {
  FILE *fp = fopen(path, "rb");
  long n;
  *buf = NULL;
  if (!fp) return TPLVM_ERR_IO;
  /* a directory opens and seeks on some systems, then says it is huge: read a byte first */
  if ((fgetc(fp) == EOF && ferror(fp)) || fseek(fp, 0, SEEK_END) != 0 || (n = ftell(fp)) < 0 ||
      fseek(fp, 0, SEEK_SET) != 0) {
    fclose(fp);
    return TPLVM_ERR_IO;
  }
  *buf = (char *)tplvm__alloc(ctx, (size_t)n + 1);
  if (!*buf) {
    fclose(fp);
    return TPLVM_ERR_OUT_OF_MEMORY;
  }
  if (fread(*buf, 1, (size_t)n, fp) != (size_t)n) {
    fclose(fp);
    tplvm__free(ctx, *buf);
    *buf = NULL;
    return TPLVM_ERR_IO;
  }
  fclose(fp);
  *len = (size_t)n;
  return TPLVM_OK;
}

/* Write size bytes to path: TPLVM_ERR_IO when it cannot be opened, written or closed. */
static tplvm_result tplvm__write_file(const char *path, const void *buf, size_t size) {
  tplvm_result r = TPLVM_OK;
  FILE *fp = fopen(path, "wb");
  if (!fp) return TPLVM_ERR_IO;
  if (fwrite(buf, 1, size, fp) != size) r = TPLVM_ERR_IO;
  if (fclose(fp) != 0) r = TPLVM_ERR_IO;
  return r;
}

/* Read path whole and hand it to a memory loader (fn gets out as it is). */
typedef tplvm_result (*tplvm__io_loader)(const tplvm_context *ctx, const void *buf, size_t len,
                                         void *out);
static tplvm_result tplvm__io_load_file(const tplvm_context *ctx, const char *path,
                                        tplvm__io_loader fn, void *out, const char *what) {
  char *buf;
  size_t len = 0;
  tplvm_result r;
  if ((r = tplvm__read_file(ctx, path, &buf, &len)) < 0) return TPLVM__FAIL(ctx, r, what);
  r = fn(ctx, buf, len, out);
  tplvm__free(ctx, buf);
  return r;
}

/* Save through fn into a buffer from ctx, then to path. */
static tplvm_result tplvm__io_save_file(const tplvm_context *ctx, tplvm__io_file fn,
                                        const void *obj, const char *path, const char *what) {
  size_t size;
  void *buf;
  tplvm_result r;
  tplvm__io_save(fn, obj, NULL, 0, &size);
  buf = tplvm__alloc(ctx, size);
  if (!buf) return TPLVM__FAIL(ctx, TPLVM_ERR_OUT_OF_MEMORY, what);
  r = tplvm__io_save(fn, obj, buf, size, &size);
  if (r == TPLVM_OK) r = tplvm__write_file(path, buf, size);
  tplvm__free(ctx, buf);
  return r < 0 ? TPLVM__FAIL(ctx, r, what) : r;
}
#endif

/* exp of eight doubles, for the RBF kernel's hot loops (AVX-512). Cody-Waite reduction
   k = round(x / ln2), r = x - k ln2 (two-part ln2), a degree-13 Taylor polynomial on
   |r| <= ln2/2 and vscalefpd for the 2^k; relative error below 2 ulp, arguments below -708
   give 0. Elsewhere libm's exp is used; both are exact to rounding, so results agree across
   builds. */
#ifdef TPLVM__SIMD_AVX512
TPLVM__INLINE __m512d tplvm__exp8(__m512d x) {
  const __m512d lo = _mm512_set1_pd(-708.0), hi = _mm512_set1_pd(708.0);
  const __m512d log2e = _mm512_set1_pd(1.4426950408889634);
  const __m512d ln2hi = _mm512_set1_pd(6.93147180369123816490e-01);
  const __m512d ln2lo = _mm512_set1_pd(1.90821492927058770002e-10);
  static const double c[14] = {1.0,
                               1.0,
                               0.5,
                               1.0 / 6.0,
                               1.0 / 24.0,
                               1.0 / 120.0,
                               1.0 / 720.0,
                               1.0 / 5040.0,
                               1.0 / 40320.0,
                               1.0 / 362880.0,
                               1.0 / 3628800.0,
                               1.0 / 39916800.0,
                               1.0 / 479001600.0,
                               1.0 / 6227020800.0};
  __mmask8 under = _mm512_cmp_pd_mask(x, lo, _CMP_LT_OQ);
  __m512d xc = _mm512_mask_blend_pd(_mm512_cmp_pd_mask(x, hi, _CMP_GT_OQ), x, hi);
  __m512d k, r, r2, r4, p01, p23, p45, p67, p89, pab, pcd, p;
  xc = _mm512_mask_blend_pd(under, xc, lo); /* blends, not min/max (g++ 12 warnings) */
  k = _mm512_mul_pd(xc, log2e); /* masked forms: the unmasked ones trip g++ 12 warnings */
  k = _mm512_mask_roundscale_pd(k, (__mmask8)0xFF, k,
                                _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  r = _mm512_fnmadd_pd(k, ln2lo, _mm512_fnmadd_pd(k, ln2hi, xc));
  /* Estrin's scheme: depth 5 instead of 13 dependent multiply-adds */
  r2 = _mm512_mul_pd(r, r);
  r4 = _mm512_mul_pd(r2, r2);
  p01 = _mm512_fmadd_pd(_mm512_set1_pd(c[1]), r, _mm512_set1_pd(c[0]));
  p23 = _mm512_fmadd_pd(_mm512_set1_pd(c[3]), r, _mm512_set1_pd(c[2]));
  p45 = _mm512_fmadd_pd(_mm512_set1_pd(c[5]), r, _mm512_set1_pd(c[4]));
  p67 = _mm512_fmadd_pd(_mm512_set1_pd(c[7]), r, _mm512_set1_pd(c[6]));
  p89 = _mm512_fmadd_pd(_mm512_set1_pd(c[9]), r, _mm512_set1_pd(c[8]));
  pab = _mm512_fmadd_pd(_mm512_set1_pd(c[11]), r, _mm512_set1_pd(c[10]));
  pcd = _mm512_fmadd_pd(_mm512_set1_pd(c[13]), r, _mm512_set1_pd(c[12]));
  p01 = _mm512_fmadd_pd(p23, r2, p01);
  p45 = _mm512_fmadd_pd(p67, r2, p45);
  p89 = _mm512_fmadd_pd(pab, r2, p89);
  p01 = _mm512_fmadd_pd(p45, r4, p01);
  p89 = _mm512_fmadd_pd(pcd, r4, p89);
  p = _mm512_fmadd_pd(p89, _mm512_mul_pd(r4, r4), p01);
  p = _mm512_mask_scalef_pd(p, (__mmask8)0xFF, p, k);
  return _mm512_mask_mov_pd(p, under, _mm512_setzero_pd());
}
#endif

/* v = s exp(h in) over a vector (the RBF kernel's hot loop); v may be in (element-wise). */
static void tplvm__exp_scaled(const double *in, double h, double s, double *v, int m) {
  int j = 0;
#ifdef TPLVM__SIMD_AVX512
  const __m512d vh = _mm512_set1_pd(h), vs = _mm512_set1_pd(s);
  for (; j + 8 <= m; j += 8)
    _mm512_storeu_pd(v + j,
                     _mm512_mul_pd(vs, tplvm__exp8(_mm512_mul_pd(vh, _mm512_loadu_pd(in + j)))));
#endif
  for (; j < m; ++j) v[j] = s * exp(h * in[j]);
}

/* ---- numbers in text, whatever the C locale ----
   A program that calls setlocale(LC_NUMERIC, ...) makes strtod and printf use its decimal
   comma; motion files must not depend on that. Reading takes [+-] digits [. digits]
   [e|E [+-] digits] (no hex, inf or nan), rounded correctly (to nearest, ties to even) as
   the C locale's strtod rounds; writing gives printf's "%.17g" in the C locale, character
   for character, so a double written and read back is the same double. Both are exact: a
   first estimate in double arithmetic, then corrected by comparisons in big integers. */

#define TPLVM__BIG_LIMBS 96 /* 3072 bits: 5^1074 2^53 (subnormals) with room */
typedef struct tplvm__big {
  uint32_t w[TPLVM__BIG_LIMBS]; /* little-endian limbs */
  int n;                        /* limbs in use (no leading zero limb) */
} tplvm__big;

static void tplvm__big_set(tplvm__big *a, uint64_t v) {
  a->w[0] = (uint32_t)v;
  a->w[1] = (uint32_t)(v >> 32);
  a->n = a->w[1] ? 2 : a->w[0] ? 1 : 0;
}
/* a = a m + c */
static void tplvm__big_muladd(tplvm__big *a, uint32_t m, uint32_t c) {
  uint64_t carry = c;
  int i;
  for (i = 0; i < a->n; ++i) {
    uint64_t t = (uint64_t)a->w[i] * m + carry;
    a->w[i] = (uint32_t)t;
    carry = t >> 32;
  }
  if (carry && a->n < TPLVM__BIG_LIMBS) a->w[a->n++] = (uint32_t)carry;
}
/* a = a 10^k */
static void tplvm__big_pow10(tplvm__big *a, int k) {
  for (; k >= 9; k -= 9) tplvm__big_muladd(a, 1000000000u, 0);
  for (; k > 0; --k) tplvm__big_muladd(a, 10u, 0);
}
/* a = a 2^k */
static void tplvm__big_shl(tplvm__big *a, int k) {
  int limbs = k / 32, bits = k % 32, i;
  if (!a->n) return;
  if (a->n + limbs + 1 > TPLVM__BIG_LIMBS) limbs = TPLVM__BIG_LIMBS - a->n - 1; /* not reached */
  for (i = a->n - 1; i >= 0; --i) a->w[i + limbs] = a->w[i];
  for (i = 0; i < limbs; ++i) a->w[i] = 0;
  a->n += limbs;
  if (bits) {
    uint32_t carry = 0;
    for (i = limbs; i < a->n; ++i) {
      uint32_t t = a->w[i];
      a->w[i] = (t << bits) | carry;
      carry = t >> (32 - bits);
    }
    if (carry) a->w[a->n++] = carry;
  }
}
static int tplvm__big_cmp(const tplvm__big *a, const tplvm__big *b) {
  int i;
  if (a->n != b->n) return a->n < b->n ? -1 : 1;
  for (i = a->n - 1; i >= 0; --i)
    if (a->w[i] != b->w[i]) return a->w[i] < b->w[i] ? -1 : 1;
  return 0;
}
/* a = a - b, a >= b */
static void tplvm__big_sub(tplvm__big *a, const tplvm__big *b) {
  int64_t borrow = 0;
  int i;
  for (i = 0; i < a->n; ++i) {
    int64_t t = (int64_t)a->w[i] - (i < b->n ? (int64_t)b->w[i] : 0) - borrow;
    borrow = t < 0;
    a->w[i] = (uint32_t)(t + (borrow ? ((int64_t)1 << 32) : 0));
  }
  while (a->n && !a->w[a->n - 1]) a->n--;
}
/* a = b q, q < 2^64 */
static void tplvm__big_mul64(tplvm__big *a, const tplvm__big *b, uint64_t q) {
  tplvm__big hi;
  int i;
  *a = *b;
  tplvm__big_muladd(a, (uint32_t)q, 0);
  hi = *b;
  tplvm__big_muladd(&hi, (uint32_t)(q >> 32), 0);
  tplvm__big_shl(&hi, 32);
  { /* a += hi */
    uint64_t carry = 0;
    int n = hi.n > a->n ? hi.n : a->n;
    for (i = a->n; i < n; ++i) a->w[i] = 0;
    for (i = 0; i < n; ++i) {
      uint64_t t = (uint64_t)a->w[i] + (i < hi.n ? hi.w[i] : 0) + carry;
      a->w[i] = (uint32_t)t;
      carry = t >> 32;
    }
    a->n = n;
    if (carry && a->n < TPLVM__BIG_LIMBS) a->w[a->n++] = (uint32_t)carry;
  }
  while (a->n && !a->w[a->n - 1]) a->n--;
}

/* v (finite, > 0) = f 2^e with f an integer < 2^53 and e >= -1074 */
static void tplvm__dbl_split(double v, uint64_t *f, int *e) {
  int ex;
  double fr = frexp(v, &ex);
  *f = (uint64_t)ldexp(fr, 53);
  *e = ex - 53;
  if (*e < -1074) { /* subnormal: the low bits are zero */
    *f >>= (-1074 - *e);
    *e = -1074;
  }
}

/* v times 10^k in double, in steps that stay in range (an estimate) */
static double tplvm__scale10(double v, int k) {
  static const double p[9] = {1e1, 1e2, 1e4, 1e8, 1e16, 1e32, 1e64, 1e128, 1e256};
  int i, a;
  while (k > 255 || k < -255) { /* whole steps first, so v stays representable */
    v = k > 0 ? v * 1e255 : v / 1e255;
    k += k > 0 ? -255 : 255;
  }
  for (a = k < 0 ? -k : k, i = 0; a; a >>= 1, ++i)
    if (a & 1) v = k > 0 ? v * p[i] : v / p[i];
  return v;
}

/* Compare D 10^E (D from the digits) with K 2^s. */
static int tplvm__cmp_dec_bin(const tplvm__big *D, int E, uint64_t K, int s) {
  tplvm__big a = *D, b;
  tplvm__big_set(&b, K);
  if (E >= 0)
    tplvm__big_pow10(&a, E);
  else
    tplvm__big_pow10(&b, -E);
  if (s >= 0)
    tplvm__big_shl(&b, s);
  else
    tplvm__big_shl(&a, -s);
  return tplvm__big_cmp(&a, &b);
}

/* Parse text t (n <= 63 bytes, the whole of it) as a finite double. Returns 0 when it is
   not such a number or is beyond DBL_MAX after rounding. */
static int tplvm__parse_double(const char *t, size_t n, double *out) {
  const char *p = t, *end = t + n;
  tplvm__big D;
  uint64_t m19 = 0;
  int neg = 0, nd = 0, nd19 = 0, E = 0, any = 0, esign = 1, ee = 0;
  double z;
  if (n > 63) return 0; /* tokens are short: D has at most 63 digits */
  if (p < end && (*p == '+' || *p == '-')) neg = *p++ == '-';
  D.n = 0;
  for (; p < end && *p >= '0' && *p <= '9'; ++p) { /* integer digits */
    any = 1;
    if (!nd && *p == '0') continue;
    tplvm__big_muladd(&D, 10u, (uint32_t)(*p - '0'));
    if (nd19 < 19) {
      m19 = m19 * 10u + (uint64_t)(*p - '0');
      nd19++;
    }
    nd++;
  }
  if (p < end && *p == '.') {
    ++p;
    for (; p < end && *p >= '0' && *p <= '9'; ++p) {
      any = 1;
      if (!nd && *p == '0') {
        E--;
        continue;
      }
      tplvm__big_muladd(&D, 10u, (uint32_t)(*p - '0'));
      E--;
      if (nd19 < 19) {
        m19 = m19 * 10u + (uint64_t)(*p - '0');
        nd19++;
      }
      nd++;
    }
  }
  if (!any) return 0;
  if (p < end && (*p == 'e' || *p == 'E')) {
    int digits = 0;
    ++p;
    if (p < end && (*p == '+' || *p == '-')) esign = *p++ == '-' ? -1 : 1;
    for (; p < end && *p >= '0' && *p <= '9'; ++p, ++digits)
      if (ee < 100000) ee = ee * 10 + (*p - '0');
    if (!digits) return 0;
  }
  if (p != end) return 0;
  if (!nd) {
    *out = neg ? -0.0 : 0.0;
    return 1;
  }
  E += esign * ee;
  /* D 10^E, D of nd digits: beyond 10^309 it overflows, below 10^-344 it rounds to 0 */
  if (nd + E > 310) return 0;
  if (nd + E < -345) {
    *out = neg ? -0.0 : 0.0;
    return 1;
  }
  z = tplvm__scale10((double)m19, E + (nd - nd19)); /* within a few units */
  if (!(z <= DBL_MAX)) z = DBL_MAX;
  for (;;) { /* move z by one unit until D 10^E lies within half a unit of it */
    uint64_t f;
    int e, c;
    if (!(z <= DBL_MAX)) return 0;
    if (z == 0.0) { /* between 0 and the smallest subnormal: its midpoint 2^-1075 */
      c = tplvm__cmp_dec_bin(&D, E, 1u, -1075);
      if (c <= 0) break; /* a tie goes to 0, the even one */
      z = ldexp(1.0, -1074);
      continue;
    }
    tplvm__dbl_split(z, &f, &e);
    c = tplvm__cmp_dec_bin(&D, E, 2u * f + 1u, e - 1);
    if (c > 0 || (c == 0 && (f & 1u))) {
      z = nextafter(z, HUGE_VAL);
      if (c == 0) break;
      continue;
    }
    if (c == 0) break;
    if (f == ((uint64_t)1 << 52) && e > -1074)
      c = tplvm__cmp_dec_bin(&D, E, 4u * f - 1u, e - 2);
    else
      c = tplvm__cmp_dec_bin(&D, E, 2u * f - 1u, e - 1);
    if (c < 0 || (c == 0 && (f & 1u))) {
      z = nextafter(z, 0.0);
      if (c == 0) break;
      continue;
    }
    break;
  }
  if (!(z <= DBL_MAX)) return 0;
  *out = neg ? -z : z;
  return 1;
}

/* v (finite) as printf's "%.<p>g" (1 <= p <= 17) in the C locale into out (at least 32
   bytes); returns the length. */
static int tplvm__format_g(double v, int p, char *out) {
  char dg[18];
  int len = 0, k, i, nz, e;
  uint64_t f, q, P16 = 1u, P17;
  if (v != v || fabs(v) > DBL_MAX || p < 1 || p > 17) return 0;
  for (i = 1; i < p; ++i) P16 *= 10u; /* 10^(p-1) <= q < 10^p */
  P17 = P16 * 10u;
  if (v < 0.0 || (v == 0.0 && 1.0 / v < 0.0)) {
    out[len++] = '-';
    v = -v;
  }
  if (v == 0.0) {
    out[len++] = '0';
    out[len] = 0;
    return len;
  }
  tplvm__dbl_split(v, &f, &e);
  k = (int)floor(log10(v)); /* decimal exponent, corrected below */
  for (;;) {                /* q = round(v 10^(p-1-k)) exactly: v 10^(p-1-k) = P / Q */
    tplvm__big P, Q, T;
    double qd = tplvm__scale10(v, p - 1 - k);
    int c;
    tplvm__big_set(&P, f);
    tplvm__big_set(&Q, 1u);
    if (e >= 0)
      tplvm__big_shl(&P, e);
    else
      tplvm__big_shl(&Q, -e);
    if (p - 1 - k >= 0)
      tplvm__big_pow10(&P, p - 1 - k);
    else
      tplvm__big_pow10(&Q, k - p + 1);
    q = qd < 1.0 ? 0u : qd >= 1.8e19 ? (uint64_t)1.8e19 : (uint64_t)qd;
    tplvm__big_mul64(&T, &Q, q);
    while (tplvm__big_cmp(&T, &P) > 0) { /* the estimate is at most a few units high */
      --q;
      tplvm__big_mul64(&T, &Q, q);
    }
    tplvm__big_sub(&P, &T); /* the remainder */
    while (tplvm__big_cmp(&P, &Q) >= 0) {
      tplvm__big_sub(&P, &Q);
      ++q;
    }
    if (q < P16) {
      --k;
      continue;
    }
    if (q >= P17) {
      ++k;
      continue;
    }
    tplvm__big_shl(&P, 1); /* round: 2 r against Q, ties to even */
    c = tplvm__big_cmp(&P, &Q);
    if (c > 0 || (c == 0 && (q & 1u))) ++q;
    if (q == P17) {
      q = P16;
      ++k;
    }
    break;
  }
  for (i = p - 1; i >= 0; --i) {
    dg[i] = (char)('0' + q % 10u);
    q /= 10u;
  }
  for (nz = p; nz > 1 && dg[nz - 1] == '0'; --nz) {} /* significant digits kept */
  if (k < -4 || k >= p) {                            /* d.ddde+XX */
    int a = k < 0 ? -k : k;
    char ex[8];
    int ne = 0;
    out[len++] = dg[0];
    if (nz > 1) {
      out[len++] = '.';
      for (i = 1; i < nz; ++i) out[len++] = dg[i];
    }
    out[len++] = 'e';
    out[len++] = k < 0 ? '-' : '+';
    do {
      ex[ne++] = (char)('0' + a % 10);
      a /= 10;
    } while (a);
    if (ne < 2) ex[ne++] = '0';
    while (ne) out[len++] = ex[--ne];
  } else if (k >= 0) { /* ddd.ddd */
    for (i = 0; i <= k; ++i) out[len++] = dg[i];
    if (nz > k + 1) {
      out[len++] = '.';
      for (i = k + 1; i < nz; ++i) out[len++] = dg[i];
    }
  } else { /* 0.000ddd */
    out[len++] = '0';
    out[len++] = '.';
    for (i = 0; i < -k - 1; ++i) out[len++] = '0';
    for (i = 0; i < nz; ++i) out[len++] = dg[i];
  }
  out[len] = 0;
  return len;
}

static int tplvm__format_double(double v, char *out) { return tplvm__format_g(v, 17, out); }

/* ---- text output: a writer that counts when it has no buffer ---- */

typedef struct tplvm__sb {
  char *buf;
  size_t cap, len;
} tplvm__sb;

static void tplvm__sb_put(tplvm__sb *sb, const char *s) {
  size_t n = strlen(s);
  if (sb->buf && sb->len + n <= sb->cap) memcpy(sb->buf + sb->len, s, n);
  sb->len += n;
}

static void tplvm__sb_num(tplvm__sb *sb, double v) {
  char t[40];
  tplvm__format_double(v, t); /* "%.17g", whatever the locale */
  tplvm__sb_put(sb, t);
}

static void tplvm__sb_int(tplvm__sb *sb, int v) { /* v >= 0 */
  char t[16];
  int n = 15;
  t[n] = 0;
  do {
    t[--n] = (char)('0' + v % 10);
    v /= 10;
  } while (v && n > 0);
  tplvm__sb_put(sb, t + n);
}

static void tplvm__sb_g(tplvm__sb *sb, double v, int p) {
  char t[40];
  tplvm__format_g(v, p, t);
  tplvm__sb_put(sb, t);
}

/* ============================================================================================
   >>impl-linalg
   Built-in kernels operate on row-major lower factors. The OpenBLAS path reads the same memory
   as column-major upper (U = L^T), so dpotrf('U') on it yields L in our layout.
   ============================================================================================ */

typedef struct tplvm__la {
  tplvm_backend backend;     /* resolved: BUILTIN, PLAINC or OPENBLAS */
  const tplvm_parallel *par; /* the context's, or NULL: serial */
  int nws;                   /* workspaces in work (1 serial; one per task in parallel) */
  double *work;              /* nws x tplvm__la_work_size(dim) doubles, or NULL for OpenBLAS */
  int dim;                   /* largest matrix dimension the work buffer covers */
} tplvm__la;
#define TPLVM__LA_COVERS(la, d) \
  TPLVM_ASSERT((la)->backend == TPLVM_BACKEND_OPENBLAS || (d) <= (la)->dim)

/* DEFAULT with OpenBLAS compiled in: OpenBLAS from matrices of this order up, the built-in
   code below it. On one thread the built-in objective is as fast as OpenBLAS's at every order
   measured (make bench: 0.75-0.91 of its time at N = 500-4000), so OpenBLAS pays only through
   its threads, and they cost more than they give until the matrices are large: at its default
   two threads its objective took 3.8x the built-in's time at N = 100, 2.0x at 500, and at
   N = 2000 0.72x on an idle machine but 1.24x with other work running; 0.68x at 4000 (idle).
   The rule gives up the idle machine's gain between 2000 and 4000 so as never to lose. */
#ifndef TPLVM_OPENBLAS_MIN_N
#define TPLVM_OPENBLAS_MIN_N 4000
#endif

/* The backend for matrices of order n (the largest a model or call factors). */
static tplvm_result tplvm__resolve_backend(const tplvm_context *c, int n, tplvm_backend *out) {
  tplvm_backend b = c ? c->backend : TPLVM_BACKEND_DEFAULT;
  if ((int)b < 0 || b >= TPLVM_BACKEND_COUNT) return TPLVM_ERR_INVALID_BACKEND;
  if (b == TPLVM_BACKEND_DEFAULT) {
#ifdef TPLVM_USE_OPENBLAS
    b = n >= TPLVM_OPENBLAS_MIN_N ? TPLVM_BACKEND_OPENBLAS : TPLVM_BACKEND_BUILTIN;
#else
    (void)n;
    b = TPLVM_BACKEND_BUILTIN;
#endif
  }
#ifndef TPLVM_USE_OPENBLAS
  if (b == TPLVM_BACKEND_OPENBLAS) return TPLVM_ERR_INVALID_BACKEND;
#endif
  *out = b;
  return TPLVM_OK;
}

/* ---- built-in dense kernels ----
   One packed, register-blocked GEMM (BLIS-style loops: NC -> KC -> pack B -> MC -> pack A ->
   NR -> MR -> micro-kernel) carries nearly every flop; Cholesky, triangular inverse (trtri),
   L^T L (lauum) and triangular solves are recursive, splitting near n/2 and sending the
   off-diagonal blocks through it. Small diagonal blocks use simple vectorisable loops. */

/* ------------------------------------------------------------------ */
/* register / cache blocking                                           */
/* ------------------------------------------------------------------ */
/* plain-C micro-kernel tile (rows x cols of C) */
#ifndef TPLVM__MR_C
#define TPLVM__MR_C 4
#endif
#ifndef TPLVM__NR_C
#define TPLVM__NR_C 24
#endif

/* SIMD micro-kernel tile; the plain-C tile is MR_C x NR_C. Both are compiled when SIMD is
   available and chosen at run time (TPLVM_BACKEND_PLAINC), so packing takes the tile size from
   the workspace; buffers are sized for the larger of the two. */
#if defined(TPLVM__SIMD_AVX512)
#define TPLVM__MR_S 8
#define TPLVM__NR_S 24
#elif defined(TPLVM__SIMD_AVX2)
#define TPLVM__MR_S 6
#define TPLVM__NR_S 8
#else
#define TPLVM__MR_S TPLVM__MR_C
#define TPLVM__NR_S TPLVM__NR_C
#endif
#define TPLVM__MR_MAX (TPLVM__MR_S > TPLVM__MR_C ? TPLVM__MR_S : TPLVM__MR_C)
#define TPLVM__NR_MAX (TPLVM__NR_S > TPLVM__NR_C ? TPLVM__NR_S : TPLVM__NR_C)

#ifndef TPLVM__KC
#define TPLVM__KC 256
#endif
#ifndef TPLVM__MC
#define TPLVM__MC 192
#endif
#ifndef TPLVM__NC
#define TPLVM__NC 3072
#endif
/* base-case sizes of the recursive algorithms */
#ifndef TPLVM__NB_CHOL
#define TPLVM__NB_CHOL 32
#endif
#ifndef TPLVM__NB_TRI
#define TPLVM__NB_TRI 32
#endif
#ifndef TPLVM__NB_INV
#define TPLVM__NB_INV 32
#endif
/* rows per chunk for right-side triangular base case (transposed copy) */
#define TPLVM__RCH 64
#define TPLVM__SCR_SIZE (TPLVM__MAX(TPLVM__NB_TRI * TPLVM__RCH, TPLVM__NB_INV + 8))

#define TPLVM__MIN(a, b) ((a) < (b) ? (a) : (b))
#define TPLVM__MAX(a, b) ((a) > (b) ? (a) : (b))
#define TPLVM__RUP(x, m) ((((x) + (m)-1) / (m)) * (m))

typedef void (*tplvm__ukr_fn)(int kc, const double *ap, const double *bp, double *c, size_t ldc,
                              double alpha, double beta);

typedef struct tplvm__ws_s {
  tplvm__ukr_fn ukr; /* micro-kernel and its tile */
  int mr, nr;
  double *ap;                /* packed A block  (MC x KC) */
  double *bp;                /* packed B panel  (KC x NC) */
  double *tile;              /* MR x NR temp tile */
  double *scr;               /* scratch for base cases */
  const tplvm_parallel *par; /* products split across tasks when set (peers' workspaces below) */
  double *peers;             /* nws - 1 more workspaces of wsz doubles each */
  size_t wsz;
  int nws, dim, plain;
} tplvm__ws;

static size_t tplvm__ws_parts(int n, size_t *ap, size_t *bp, size_t *tile, size_t *scr) {
  size_t N = (size_t)(n < 1 ? 1 : n);
  size_t kc = TPLVM__MIN(N, (size_t)TPLVM__KC);
  *ap = TPLVM__RUP(TPLVM__RUP(TPLVM__MIN(N, (size_t)TPLVM__MC), (size_t)TPLVM__MR_MAX) * kc,
                   (size_t)8);
  *bp = TPLVM__RUP(TPLVM__RUP(TPLVM__MIN(N, (size_t)TPLVM__NC), (size_t)TPLVM__NR_MAX) * kc,
                   (size_t)8);
  *tile = TPLVM__RUP((size_t)(TPLVM__MR_MAX * TPLVM__NR_MAX), (size_t)8);
  *scr = TPLVM__RUP((size_t)TPLVM__SCR_SIZE, (size_t)8);
  return *ap + *bp + *tile + *scr;
}

/* Number of doubles of workspace needed by the routines for problems whose
   dimensions are all <= n.  Includes 64-byte alignment slack. */
static size_t tplvm__la_work_size(int n) {
  size_t a, b, t, s;
  return tplvm__ws_parts(n, &a, &b, &t, &s) + 8;
}

/* ------------------------------------------------------------------ */
/* micro-kernels: C[MR x NR] = alpha * sum_p Ap[p][:] (x) Bp[p][:] + beta*C */
/* beta == 0 => C not read.  Ap: kc x MR, Bp: kc x NR, 64-byte aligned.  */
/* ------------------------------------------------------------------ */

/* plain C micro-kernel: always compiled, written for auto-vectorisation.
   Rows are unrolled by hand (separate accumulator arrays, one per row) and
   the inner loop runs over the constant NR_C columns, so gcc/clang keep the
   accumulators in vector registers.  fma() is used when the target has a
   fast fused multiply-add (FP_FAST_FMA), which also makes the result
   independent of -ffp-contract (gcc disables contraction under -std=c99). */
#if defined(FP_FAST_FMA)
#define TPLVM__MADD(a, b, c) fma(a, b, c)
#else
#define TPLVM__MADD(a, b, c) ((a) * (b) + (c))
#endif
#if TPLVM__MR_C != 4 && TPLVM__MR_C != 6 && TPLVM__MR_C != 8
#error "TPLVM__MR_C must be 4, 6 or 8"
#endif
#define TPLVM__CST(r, cr) \
  do { \
    double *TPLVM__RESTRICT o_ = c + (size_t)(r)*ldc; \
    if (beta == 0.0) \
      for (j = 0; j < TPLVM__NR_C; ++j) o_[j] = alpha * cr[j]; \
    else \
      for (j = 0; j < TPLVM__NR_C; ++j) o_[j] = alpha * cr[j] + beta * o_[j]; \
  } while (0)
static void tplvm__ukr_c(int kc, const double *TPLVM__RESTRICT ap, const double *TPLVM__RESTRICT bp,
                         double *TPLVM__RESTRICT c, size_t ldc, double alpha, double beta) {
  double c0[TPLVM__NR_C], c1[TPLVM__NR_C], c2[TPLVM__NR_C], c3[TPLVM__NR_C];
#if TPLVM__MR_C > 4
  double c4[TPLVM__NR_C], c5[TPLVM__NR_C];
#endif
#if TPLVM__MR_C > 6
  double c6[TPLVM__NR_C], c7[TPLVM__NR_C];
#endif
  int j, p;
  for (j = 0; j < TPLVM__NR_C; ++j) {
    c0[j] = 0.0;
    c1[j] = 0.0;
    c2[j] = 0.0;
    c3[j] = 0.0;
#if TPLVM__MR_C > 4
    c4[j] = 0.0;
    c5[j] = 0.0;
#endif
#if TPLVM__MR_C > 6
    c6[j] = 0.0;
    c7[j] = 0.0;
#endif
  }
  for (p = 0; p < kc; ++p) {
    const double *TPLVM__RESTRICT b = bp + (size_t)p * TPLVM__NR_C;
    const double *TPLVM__RESTRICT a = ap + (size_t)p * TPLVM__MR_C;
    double a0 = a[0], a1 = a[1], a2 = a[2], a3 = a[3];
#if TPLVM__MR_C > 4
    double a4 = a[4], a5 = a[5];
#endif
#if TPLVM__MR_C > 6
    double a6 = a[6], a7 = a[7];
#endif
    for (j = 0; j < TPLVM__NR_C; ++j) {
      double bj = b[j];
      c0[j] = TPLVM__MADD(a0, bj, c0[j]);
      c1[j] = TPLVM__MADD(a1, bj, c1[j]);
      c2[j] = TPLVM__MADD(a2, bj, c2[j]);
      c3[j] = TPLVM__MADD(a3, bj, c3[j]);
#if TPLVM__MR_C > 4
      c4[j] = TPLVM__MADD(a4, bj, c4[j]);
      c5[j] = TPLVM__MADD(a5, bj, c5[j]);
#endif
#if TPLVM__MR_C > 6
      c6[j] = TPLVM__MADD(a6, bj, c6[j]);
      c7[j] = TPLVM__MADD(a7, bj, c7[j]);
#endif
    }
  }
  TPLVM__CST(0, c0);
  TPLVM__CST(1, c1);
  TPLVM__CST(2, c2);
  TPLVM__CST(3, c3);
#if TPLVM__MR_C > 4
  TPLVM__CST(4, c4);
  TPLVM__CST(5, c5);
#endif
#if TPLVM__MR_C > 6
  TPLVM__CST(6, c6);
  TPLVM__CST(7, c7);
#endif
}

#if defined(TPLVM__SIMD_AVX512)
/* 8 x 24 tile: 24 zmm accumulators, 3 B vectors, A broadcast from memory */
#define TPLVM__K512_ROW(i) \
  do { \
    __m512d a_ = _mm512_set1_pd(ap[i]); \
    c##i##0 = _mm512_fmadd_pd(a_, b0, c##i##0); \
    c##i##1 = _mm512_fmadd_pd(a_, b1, c##i##1); \
    c##i##2 = _mm512_fmadd_pd(a_, b2, c##i##2); \
  } while (0)
#define TPLVM__K512_STEP \
  do { \
    __m512d b0 = _mm512_load_pd(bp); \
    __m512d b1 = _mm512_load_pd(bp + 8); \
    __m512d b2 = _mm512_load_pd(bp + 16); \
    TPLVM__K512_ROW(0); \
    TPLVM__K512_ROW(1); \
    TPLVM__K512_ROW(2); \
    TPLVM__K512_ROW(3); \
    TPLVM__K512_ROW(4); \
    TPLVM__K512_ROW(5); \
    TPLVM__K512_ROW(6); \
    TPLVM__K512_ROW(7); \
    ap += 8; \
    bp += 24; \
  } while (0)
#define TPLVM__K512_ST(i) \
  do { \
    double *r_ = c + (size_t)(i)*ldc; \
    if (bz) { \
      _mm512_storeu_pd(r_, _mm512_mul_pd(va, c##i##0)); \
      _mm512_storeu_pd(r_ + 8, _mm512_mul_pd(va, c##i##1)); \
      _mm512_storeu_pd(r_ + 16, _mm512_mul_pd(va, c##i##2)); \
    } else { \
      _mm512_storeu_pd(r_, _mm512_fmadd_pd(va, c##i##0, _mm512_mul_pd(vb, _mm512_loadu_pd(r_)))); \
      _mm512_storeu_pd(r_ + 8, \
                       _mm512_fmadd_pd(va, c##i##1, _mm512_mul_pd(vb, _mm512_loadu_pd(r_ + 8)))); \
      _mm512_storeu_pd(r_ + 16, \
                       _mm512_fmadd_pd(va, c##i##2, _mm512_mul_pd(vb, _mm512_loadu_pd(r_ + 16)))); \
    } \
  } while (0)

static void tplvm__ukr_avx512(int kc, const double *TPLVM__RESTRICT ap,
                              const double *TPLVM__RESTRICT bp, double *TPLVM__RESTRICT c,
                              size_t ldc, double alpha, double beta) {
  __m512d c00 = _mm512_setzero_pd(), c01 = c00, c02 = c00;
  __m512d c10 = c00, c11 = c00, c12 = c00;
  __m512d c20 = c00, c21 = c00, c22 = c00;
  __m512d c30 = c00, c31 = c00, c32 = c00;
  __m512d c40 = c00, c41 = c00, c42 = c00;
  __m512d c50 = c00, c51 = c00, c52 = c00;
  __m512d c60 = c00, c61 = c00, c62 = c00;
  __m512d c70 = c00, c71 = c00, c72 = c00;
  __m512d va, vb;
  int p, bz = (beta == 0.0);
  int i;
  for (i = 0; i < 8; ++i) {
    _mm_prefetch((const char *)(c + (size_t)i * ldc), _MM_HINT_T0);
    _mm_prefetch((const char *)(c + (size_t)i * ldc + 23), _MM_HINT_T0);
  }
  for (p = 0; p + 4 <= kc; p += 4) {
    TPLVM__K512_STEP;
    TPLVM__K512_STEP;
    TPLVM__K512_STEP;
    TPLVM__K512_STEP;
  }
  for (; p < kc; ++p) TPLVM__K512_STEP;
  va = _mm512_set1_pd(alpha);
  vb = _mm512_set1_pd(beta);
  TPLVM__K512_ST(0);
  TPLVM__K512_ST(1);
  TPLVM__K512_ST(2);
  TPLVM__K512_ST(3);
  TPLVM__K512_ST(4);
  TPLVM__K512_ST(5);
  TPLVM__K512_ST(6);
  TPLVM__K512_ST(7);
}

#elif defined(TPLVM__SIMD_AVX2)
/* 6 x 8 tile: 12 ymm accumulators */
#define TPLVM__K256_ROW(i) \
  do { \
    __m256d a_ = _mm256_broadcast_sd(ap + i); \
    c##i##0 = _mm256_fmadd_pd(a_, b0, c##i##0); \
    c##i##1 = _mm256_fmadd_pd(a_, b1, c##i##1); \
  } while (0)
#define TPLVM__K256_STEP \
  do { \
    __m256d b0 = _mm256_load_pd(bp); \
    __m256d b1 = _mm256_load_pd(bp + 4); \
    TPLVM__K256_ROW(0); \
    TPLVM__K256_ROW(1); \
    TPLVM__K256_ROW(2); \
    TPLVM__K256_ROW(3); \
    TPLVM__K256_ROW(4); \
    TPLVM__K256_ROW(5); \
    ap += 6; \
    bp += 8; \
  } while (0)
#define TPLVM__K256_ST(i) \
  do { \
    double *r_ = c + (size_t)(i)*ldc; \
    if (bz) { \
      _mm256_storeu_pd(r_, _mm256_mul_pd(va, c##i##0)); \
      _mm256_storeu_pd(r_ + 4, _mm256_mul_pd(va, c##i##1)); \
    } else { \
      _mm256_storeu_pd(r_, _mm256_fmadd_pd(va, c##i##0, _mm256_mul_pd(vb, _mm256_loadu_pd(r_)))); \
      _mm256_storeu_pd(r_ + 4, \
                       _mm256_fmadd_pd(va, c##i##1, _mm256_mul_pd(vb, _mm256_loadu_pd(r_ + 4)))); \
    } \
  } while (0)
static void tplvm__ukr_avx2(int kc, const double *TPLVM__RESTRICT ap,
                            const double *TPLVM__RESTRICT bp, double *TPLVM__RESTRICT c, size_t ldc,
                            double alpha, double beta) {
  __m256d c00 = _mm256_setzero_pd(), c01 = c00;
  __m256d c10 = c00, c11 = c00, c20 = c00, c21 = c00;
  __m256d c30 = c00, c31 = c00, c40 = c00, c41 = c00;
  __m256d c50 = c00, c51 = c00;
  __m256d va, vb;
  int p, bz = (beta == 0.0);
  for (p = 0; p + 2 <= kc; p += 2) {
    TPLVM__K256_STEP;
    TPLVM__K256_STEP;
  }
  for (; p < kc; ++p) TPLVM__K256_STEP;
  va = _mm256_set1_pd(alpha);
  vb = _mm256_set1_pd(beta);
  TPLVM__K256_ST(0);
  TPLVM__K256_ST(1);
  TPLVM__K256_ST(2);
  TPLVM__K256_ST(3);
  TPLVM__K256_ST(4);
  TPLVM__K256_ST(5);
}
#endif

static tplvm__ws tplvm__ws_init(double *work, int n, int plain) {
  tplvm__ws w;
  size_t a, b, t, s;
  double *p = (double *)(((uintptr_t)work + 63u) & ~(uintptr_t)63u);
  tplvm__ws_parts(n, &a, &b, &t, &s);
  w.ukr = tplvm__ukr_c;
  w.mr = TPLVM__MR_C;
  w.nr = TPLVM__NR_C;
#if defined(TPLVM__SIMD_AVX512)
  if (!plain) {
    w.ukr = tplvm__ukr_avx512;
    w.mr = TPLVM__MR_S;
    w.nr = TPLVM__NR_S;
  }
#elif defined(TPLVM__SIMD_AVX2)
  if (!plain) {
    w.ukr = tplvm__ukr_avx2;
    w.mr = TPLVM__MR_S;
    w.nr = TPLVM__NR_S;
  }
#else
  (void)plain;
#endif
  w.ap = p;
  w.tile = p + a;
  w.scr = w.tile + t;
  w.bp = w.scr + s;
  w.par = NULL;
  w.peers = NULL;
  w.wsz = tplvm__la_work_size(n);
  w.nws = 1;
  w.dim = n;
  w.plain = plain;
  return w;
}

/* The workspace of la for problems of dimension <= n: its first slice, and the others as
   peers for parallel products when la has a parallel hook and several slices. */
static tplvm__ws tplvm__ws_la(const tplvm__la *la, int n) {
  tplvm__ws w = tplvm__ws_init(la->work, n, la->backend == TPLVM_BACKEND_PLAINC);
  if (la->par && la->par->run && la->nws > 1) {
    w.wsz = tplvm__la_work_size(la->dim); /* slices are laid out for la's dimension */
    w.par = la->par;
    w.nws = la->nws;
    w.peers = la->work + w.wsz;
    w.dim = n;
  }
  return w;
}

/* ------------------------------------------------------------------ */
/* packing                                                             */
/* ------------------------------------------------------------------ */
/* op(A)(i,p), i<mc, p<kc  ->  slivers of MR rows, k-major */
static void tplvm__pack_a(int MRv, int ta, int mc, int kc, const double *TPLVM__RESTRICT a,
                          size_t lda, double *TPLVM__RESTRICT ap) {
  int i0, i, p;
  for (i0 = 0; i0 < mc; i0 += MRv) {
    int mr = TPLVM__MIN(MRv, mc - i0);
    if (!ta) {
      if (mr == MRv) {
        const double *TPLVM__RESTRICT r = a + (size_t)i0 * lda;
        for (p = 0; p < kc; ++p)
          for (i = 0; i < MRv; ++i) ap[(size_t)p * MRv + i] = r[(size_t)i * lda + p];
      } else {
        const double *TPLVM__RESTRICT r = a + (size_t)i0 * lda;
        for (p = 0; p < kc; ++p) {
          for (i = 0; i < mr; ++i) ap[(size_t)p * MRv + i] = r[(size_t)i * lda + p];
          for (; i < MRv; ++i) ap[(size_t)p * MRv + i] = 0.0;
        }
      }
    } else {
      for (p = 0; p < kc; ++p) {
        const double *TPLVM__RESTRICT s = a + (size_t)p * lda + i0;
        if (mr == MRv) {
          for (i = 0; i < MRv; ++i) ap[(size_t)p * MRv + i] = s[i];
        } else {
          for (i = 0; i < mr; ++i) ap[(size_t)p * MRv + i] = s[i];
          for (; i < MRv; ++i) ap[(size_t)p * MRv + i] = 0.0;
        }
      }
    }
    ap += (size_t)MRv * kc;
  }
}

/* op(B)(p,j), p<kc, j<nc  ->  slivers of NR columns, k-major */
static void tplvm__pack_b(int NRv, int tb, int kc, int nc, const double *TPLVM__RESTRICT b,
                          size_t ldb, double *TPLVM__RESTRICT bp) {
  int j0, j, p;
  for (j0 = 0; j0 < nc; j0 += NRv) {
    int nr = TPLVM__MIN(NRv, nc - j0);
    if (!tb) {
      for (p = 0; p < kc; ++p) {
        const double *TPLVM__RESTRICT s = b + (size_t)p * ldb + j0;
        if (nr == NRv) {
          for (j = 0; j < NRv; ++j) bp[(size_t)p * NRv + j] = s[j];
        } else {
          for (j = 0; j < nr; ++j) bp[(size_t)p * NRv + j] = s[j];
          for (; j < NRv; ++j) bp[(size_t)p * NRv + j] = 0.0;
        }
      }
    } else {
      const double *TPLVM__RESTRICT r = b + (size_t)j0 * ldb;
      if (nr == NRv) {
        for (p = 0; p < kc; ++p)
          for (j = 0; j < NRv; ++j) bp[(size_t)p * NRv + j] = r[(size_t)j * ldb + p];
      } else {
        for (p = 0; p < kc; ++p) {
          for (j = 0; j < nr; ++j) bp[(size_t)p * NRv + j] = r[(size_t)j * ldb + p];
          for (; j < NRv; ++j) bp[(size_t)p * NRv + j] = 0.0;
        }
      }
    }
    bp += (size_t)NRv * kc;
  }
}

/* ------------------------------------------------------------------ */
/* GEMM driver                                                         */
/*   C = alpha op(A) op(B) + beta C ;  lower!=0: only C(i,j), j<=i     */
/* ------------------------------------------------------------------ */
static void tplvm__scale(int m, int n, double beta, double *c, size_t ldc, int lower) {
  int i, j;
  if (beta == 1.0) return;
  for (i = 0; i < m; ++i) {
    double *r = c + (size_t)i * ldc;
    int je = lower ? TPLVM__MIN(n, i + 1) : n;
    if (beta == 0.0)
      for (j = 0; j < je; ++j) r[j] = 0.0;
    else
      for (j = 0; j < je; ++j) r[j] *= beta;
  }
}

/* split total into nearly equal blocks of at most bmax, multiple of q */
static int tplvm__blk(int total, int bmax, int q) {
  int nb, b;
  if (total <= bmax) return total;
  nb = (total + bmax - 1) / bmax;
  b = (total + nb - 1) / nb;
  b = TPLVM__RUP(b, q);
  return TPLVM__MIN(b, bmax);
}

/* One task's rows of C: rows row0 .. row0 + m - 1 of the whole product, row0 a multiple of the
   micro-kernel's MR, so that every element is computed exactly as the whole product would
   compute it (the lower-triangle tests use the rows' place in the whole). */
static void tplvm__gemm_rows(const tplvm__ws *ws, int ta, int tb, int m, int n, int k, double alpha,
                             const double *a, size_t lda, const double *b, size_t ldb, double beta,
                             double *c, size_t ldc, int lower, int row0) {
  int jc, pc, ic, jr, ir;
  int kcb, mcb, ncb;
  double *TPLVM__RESTRICT ap = ws->ap;
  double *TPLVM__RESTRICT bp = ws->bp;
  double *TPLVM__RESTRICT tile = ws->tile;
  const int MRv = ws->mr, NRv = ws->nr;
  const tplvm__ukr_fn ukr = ws->ukr;
  if (m <= 0 || n <= 0) return;
  if (k <= 0 || alpha == 0.0) {
    tplvm__scale(m, n, beta, c, ldc, lower);
    return;
  }
  kcb = tplvm__blk(k, TPLVM__KC, 4);
  mcb = tplvm__blk(m, TPLVM__MC, MRv);
  ncb = tplvm__blk(n, TPLVM__NC, NRv);
  for (jc = 0; jc < n; jc += ncb) {
    int nc = TPLVM__MIN(ncb, n - jc);
    if (lower && jc > row0 + m - 1) break;
    for (pc = 0; pc < k; pc += kcb) {
      int kc = TPLVM__MIN(kcb, k - pc);
      double bet = (pc == 0) ? beta : 1.0;
      const double *bsrc = tb ? b + (size_t)jc * ldb + pc : b + (size_t)pc * ldb + jc;
      tplvm__pack_b(NRv, tb, kc, nc, bsrc, ldb, bp);
      for (ic = 0; ic < m; ic += mcb) {
        int mc = TPLVM__MIN(mcb, m - ic);
        const double *asrc;
        int jend;
        if (lower && row0 + ic + mc - 1 < jc) continue;
        asrc = ta ? a + (size_t)pc * lda + ic : a + (size_t)ic * lda + pc;
        tplvm__pack_a(MRv, ta, mc, kc, asrc, lda, ap);
        /* columns needed by this row block */
        jend = lower ? TPLVM__MIN(nc, row0 + ic + mc - jc) : nc;
        for (jr = 0; jr < jend; jr += NRv) {
          int nr = TPLVM__MIN(NRv, nc - jr);
          const double *bpp = bp + (size_t)jr * kc;
          int gj = jc + jr;
          ir = 0;
          if (lower && gj > row0 + ic) ir = ((gj - row0 - ic) / MRv) * MRv;
          for (; ir < mc; ir += MRv) {
            int mr = TPLVM__MIN(MRv, mc - ir);
            int gi = ic + ir, ga = row0 + gi; /* local and whole-product row */
            double *cc = c + (size_t)gi * ldc + gj;
            int straddle = lower && (ga < gj + nr - 1);
            if (lower && ga + mr - 1 < gj) continue;
            if (mr == MRv && nr == NRv && !straddle) {
              ukr(kc, ap + (size_t)ir * kc, bpp, cc, ldc, alpha, bet);
            } else {
              int i, j;
              ukr(kc, ap + (size_t)ir * kc, bpp, tile, NRv, 1.0, 0.0);
              for (i = 0; i < mr; ++i) {
                double *cr = cc + (size_t)i * ldc;
                const double *tr = tile + (size_t)i * NRv;
                int je = nr;
                if (lower) je = TPLVM__MIN(nr, ga + i - gj + 1);
                if (bet == 0.0)
                  for (j = 0; j < je; ++j) cr[j] = alpha * tr[j];
                else if (bet == 1.0)
                  for (j = 0; j < je; ++j) cr[j] += alpha * tr[j];
                else
                  for (j = 0; j < je; ++j) cr[j] = alpha * tr[j] + bet * cr[j];
              }
            }
          }
        }
      }
    }
  }
}

/* Products big enough to split: below this many multiply-adds waking the tasks and packing
   B once per task cost more than they save (make bench, two threads, objective time against
   one thread at N = 500 / 1000 / 2000: 1.23 / 1.13 / 0.83 splitting from 64^3, 1.06 / 1.04 /
   0.80 from 4e6, 1.00 / 1.03 / 0.76 from 3e7). */
#ifndef TPLVM__PAR_MIN_WORK
#define TPLVM__PAR_MIN_WORK 3e7
#endif

/* Task k's workspace in a split job: ws itself for task 0, its k-th peer slice else; serial
   inside (no nested split). */
static tplvm__ws tplvm__ws_task(const tplvm__ws *ws, int k) {
  tplvm__ws own =
      k == 0 ? *ws : tplvm__ws_init(ws->peers + (size_t)(k - 1) * ws->wsz, ws->dim, ws->plain);
  own.par = NULL;
  return own;
}

typedef struct tplvm__gemm_job {
  const tplvm__ws *ws;
  int ta, tb, n, k, lower, bounds[65];
  double alpha, beta;
  const double *a, *b;
  size_t lda, ldb, ldc;
  double *c;
} tplvm__gemm_job;

static void tplvm__gemm_task(void *arg, int t) {
  const tplvm__gemm_job *J = (const tplvm__gemm_job *)arg;
  int r0 = J->bounds[t], rows = J->bounds[t + 1] - r0;
  tplvm__ws own;
  if (rows <= 0) return;
  own = tplvm__ws_task(J->ws, t);
  tplvm__gemm_rows(&own, J->ta, J->tb, rows, J->n, J->k, J->alpha,
                   J->ta ? J->a + r0 : J->a + (size_t)r0 * J->lda, J->lda, J->b, J->ldb, J->beta,
                   J->c + (size_t)r0 * J->ldc, J->ldc, J->lower, r0);
}

/* C = alpha op(A) op(B) + beta C (lower: only j <= i), split by rows of C across the tasks of
   ws's parallel hook when it has one and the product is large: row blocks are multiples of MR
   (the last takes the rest), of equal work (a lower triangle's rows weighted by their length),
   so each element is computed as the serial code computes it. */
static void tplvm__gemm_core(const tplvm__ws *ws, int ta, int tb, int m, int n, int k, double alpha,
                             const double *a, size_t lda, const double *b, size_t ldb, double beta,
                             double *c, size_t ldc, int lower) {
  tplvm__gemm_job J;
  int T, t, mr = ws->mr;
  double work = (double)m * n * k * (lower ? 0.5 : 1.0);
  T = ws->par ? TPLVM__MIN(TPLVM__MIN(ws->nws, ws->par->n_threads), 64) : 1;
  if (T > m / mr) T = m / mr;
  if (T < 2 || k <= 0 || alpha == 0.0 || work < TPLVM__PAR_MIN_WORK) {
    tplvm__gemm_rows(ws, ta, tb, m, n, k, alpha, a, lda, b, ldb, beta, c, ldc, lower, 0);
    return;
  }
  J.bounds[0] = 0;
  for (t = 1; t < T;
       ++t) { /* equal work: rows for a rectangle, their square root's for a triangle */
    double f = (double)t / T;
    int r = (int)(m * (lower ? sqrt(f) : f));
    r = r / mr * mr;
    if (r < J.bounds[t - 1]) r = J.bounds[t - 1];
    J.bounds[t] = r;
  }
  J.bounds[T] = m;
  J.ws = ws;
  J.ta = ta;
  J.tb = tb;
  J.n = n;
  J.k = k;
  J.lower = lower;
  J.alpha = alpha;
  J.beta = beta;
  J.a = a;
  J.b = b;
  J.lda = lda;
  J.ldb = ldb;
  J.ldc = ldc;
  J.c = c;
  ws->par->run(tplvm__gemm_task, &J, T, ws->par->user_data);
}

/* ------------------------------------------------------------------ */
/* small helpers                                                       */
/* ------------------------------------------------------------------ */
static double tplvm__dot(int n, const double *TPLVM__RESTRICT x, const double *TPLVM__RESTRICT y) {
  double s[8] = {0, 0, 0, 0, 0, 0, 0, 0};
  double r;
  int i = 0, j;
  for (; i + 8 <= n; i += 8)
    for (j = 0; j < 8; ++j) s[j] += x[i + j] * y[i + j];
  r = ((s[0] + s[4]) + (s[1] + s[5])) + ((s[2] + s[6]) + (s[3] + s[7]));
  for (; i < n; ++i) r += x[i] * y[i];
  return r;
}

static void tplvm__axpy(int n, double al, const double *TPLVM__RESTRICT x,
                        double *TPLVM__RESTRICT y) {
  int i;
  for (i = 0; i < n; ++i) y[i] += al * x[i];
}

static int tplvm__split(int n) {
  int n1;
  if (n >= 16) {
    n1 = ((n + 8) / 16) * 8;
  } else {
    n1 = n / 2;
  }
  if (n1 < 1) n1 = 1;
  return n1;
}

/* ------------------------------------------------------------------ */
/* triangular base case, left side:                                     */
/*   X (nt x m) <- op(T) X  (solve=0)  or  op(T)^{-1} X (solve=1)         */
/*   T lower, nt x nt; op(T) = T (trans=0) or T^T (trans=1)             */
/* ------------------------------------------------------------------ */
#define TPLVM__TW 16 /* column strip kept in registers */
static void tplvm__tri_left_base(int trans, int solve, int nt, int m,
                                 const double *TPLVM__RESTRICT t, size_t ldt,
                                 double *TPLVM__RESTRICT x, size_t ldx) {
  int c0, ii, j, l;
  /* rows processed ascending for (notrans,solve) and (trans,mult),
       descending otherwise; row i combines rows j<i (notrans) or j>i (trans) */
  int asc = (trans == !solve);
  for (c0 = 0; c0 < m; c0 += TPLVM__TW) {
    int w = TPLVM__MIN(TPLVM__TW, m - c0);
    double *TPLVM__RESTRICT xc = x + c0;
    for (ii = 0; ii < nt; ++ii) {
      int i = asc ? ii : nt - 1 - ii;
      int jb = trans ? i + 1 : 0, je = trans ? nt : i;
      double dg = t[(size_t)i * ldt + i];
      double sc = solve ? 1.0 : dg;
      double sg = solve ? -1.0 : 1.0;
      double *TPLVM__RESTRICT xi = xc + (size_t)i * ldx;
      if (w == TPLVM__TW) {
        double s[TPLVM__TW];
        for (l = 0; l < TPLVM__TW; ++l) s[l] = sc * xi[l];
        for (j = jb; j < je; ++j) {
          double tij = sg * (trans ? t[(size_t)j * ldt + i] : t[(size_t)i * ldt + j]);
          const double *TPLVM__RESTRICT xj = xc + (size_t)j * ldx;
          for (l = 0; l < TPLVM__TW; ++l) s[l] = TPLVM__MADD(tij, xj[l], s[l]);
        }
        if (solve) {
          double d = 1.0 / dg;
          for (l = 0; l < TPLVM__TW; ++l) xi[l] = s[l] * d;
        } else {
          for (l = 0; l < TPLVM__TW; ++l) xi[l] = s[l];
        }
      } else {
        double s[TPLVM__TW];
        for (l = 0; l < w; ++l) s[l] = sc * xi[l];
        for (j = jb; j < je; ++j) {
          double tij = sg * (trans ? t[(size_t)j * ldt + i] : t[(size_t)i * ldt + j]);
          const double *TPLVM__RESTRICT xj = xc + (size_t)j * ldx;
          for (l = 0; l < w; ++l) s[l] = TPLVM__MADD(tij, xj[l], s[l]);
        }
        if (solve) {
          double d = 1.0 / dg;
          for (l = 0; l < w; ++l) xi[l] = s[l] * d;
        } else {
          for (l = 0; l < w; ++l) xi[l] = s[l];
        }
      }
    }
  }
}

/* right side: X (m x nt) <- X op(T) or X op(T)^{-1}; via transposed chunks */
static void tplvm__tri_right_base(const tplvm__ws *ws, int trans, int solve, int nt, int m,
                                  const double *t, size_t ldt, double *x, size_t ldx) {
  double *y = ws->scr;
  int r0, r, j;
  for (r0 = 0; r0 < m; r0 += TPLVM__RCH) {
    int rw = TPLVM__MIN(TPLVM__RCH, m - r0);
    for (r = 0; r < rw; ++r) {
      const double *xr = x + (size_t)(r0 + r) * ldx;
      for (j = 0; j < nt; ++j) y[(size_t)j * TPLVM__RCH + r] = xr[j];
    }
    tplvm__tri_left_base(!trans, solve, nt, rw, t, ldt, y, TPLVM__RCH);
    for (r = 0; r < rw; ++r) {
      double *xr = x + (size_t)(r0 + r) * ldx;
      for (j = 0; j < nt; ++j) xr[j] = y[(size_t)j * TPLVM__RCH + r];
    }
  }
}

/* recursive triangular multiply / solve.
   side=0: X is nt x m, X <- op(T)^{(-1)} X
   side=1: X is m x nt, X <- X op(T)^{(-1)} */
static void tplvm__tri(const tplvm__ws *ws, int side, int trans, int solve, int nt, int m,
                       const double *t, size_t ldt, double *x, size_t ldx) {
  int n1, n2;
  const double *t11, *t21, *t22;
  double *x1, *x2;
  if (nt <= 0 || m <= 0) return;
  if (nt <= TPLVM__NB_TRI) {
    if (side == 0)
      tplvm__tri_left_base(trans, solve, nt, m, t, ldt, x, ldx);
    else
      tplvm__tri_right_base(ws, trans, solve, nt, m, t, ldt, x, ldx);
    return;
  }
  n1 = tplvm__split(nt);
  n2 = nt - n1;
  t11 = t;
  t21 = t + (size_t)n1 * ldt;
  t22 = t21 + n1;
  x1 = x;
  x2 = side == 0 ? x + (size_t)n1 * ldx : x + n1;
  if (side == 0) {
    if (!trans && !solve) {
      tplvm__tri(ws, 0, 0, 0, n2, m, t22, ldt, x2, ldx);
      tplvm__gemm_core(ws, 0, 0, n2, m, n1, 1.0, t21, ldt, x1, ldx, 1.0, x2, ldx, 0);
      tplvm__tri(ws, 0, 0, 0, n1, m, t11, ldt, x1, ldx);
    } else if (!trans && solve) {
      tplvm__tri(ws, 0, 0, 1, n1, m, t11, ldt, x1, ldx);
      tplvm__gemm_core(ws, 0, 0, n2, m, n1, -1.0, t21, ldt, x1, ldx, 1.0, x2, ldx, 0);
      tplvm__tri(ws, 0, 0, 1, n2, m, t22, ldt, x2, ldx);
    } else if (trans && !solve) {
      tplvm__tri(ws, 0, 1, 0, n1, m, t11, ldt, x1, ldx);
      tplvm__gemm_core(ws, 1, 0, n1, m, n2, 1.0, t21, ldt, x2, ldx, 1.0, x1, ldx, 0);
      tplvm__tri(ws, 0, 1, 0, n2, m, t22, ldt, x2, ldx);
    } else {
      tplvm__tri(ws, 0, 1, 1, n2, m, t22, ldt, x2, ldx);
      tplvm__gemm_core(ws, 1, 0, n1, m, n2, -1.0, t21, ldt, x2, ldx, 1.0, x1, ldx, 0);
      tplvm__tri(ws, 0, 1, 1, n1, m, t11, ldt, x1, ldx);
    }
  } else {
    if (!trans && !solve) {
      tplvm__tri(ws, 1, 0, 0, n1, m, t11, ldt, x1, ldx);
      tplvm__gemm_core(ws, 0, 0, m, n1, n2, 1.0, x2, ldx, t21, ldt, 1.0, x1, ldx, 0);
      tplvm__tri(ws, 1, 0, 0, n2, m, t22, ldt, x2, ldx);
    } else if (!trans && solve) {
      tplvm__tri(ws, 1, 0, 1, n2, m, t22, ldt, x2, ldx);
      tplvm__gemm_core(ws, 0, 0, m, n1, n2, -1.0, x2, ldx, t21, ldt, 1.0, x1, ldx, 0);
      tplvm__tri(ws, 1, 0, 1, n1, m, t11, ldt, x1, ldx);
    } else if (trans && !solve) {
      tplvm__tri(ws, 1, 1, 0, n2, m, t22, ldt, x2, ldx);
      tplvm__gemm_core(ws, 0, 1, m, n2, n1, 1.0, x1, ldx, t21, ldt, 1.0, x2, ldx, 0);
      tplvm__tri(ws, 1, 1, 0, n1, m, t11, ldt, x1, ldx);
    } else {
      tplvm__tri(ws, 1, 1, 1, n1, m, t11, ldt, x1, ldx);
      tplvm__gemm_core(ws, 0, 1, m, n2, n1, -1.0, x1, ldx, t21, ldt, 1.0, x2, ldx, 0);
      tplvm__tri(ws, 1, 1, 1, n2, m, t22, ldt, x2, ldx);
    }
  }
}

typedef struct tplvm__tri_job {
  const tplvm__ws *ws;
  int side, trans, solve, nt, bounds[65];
  const double *t;
  size_t ldt, ldx;
  double *x;
} tplvm__tri_job;

static void tplvm__tri_task(void *arg, int k) {
  const tplvm__tri_job *J = (const tplvm__tri_job *)arg;
  int r0 = J->bounds[k], cnt = J->bounds[k + 1] - r0;
  tplvm__ws own;
  if (cnt <= 0) return;
  own = tplvm__ws_task(J->ws, k);
  tplvm__tri(&own, J->side, J->trans, J->solve, J->nt, cnt, J->t, J->ldt,
             J->side == 0 ? J->x + r0 : J->x + (size_t)r0 * J->ldx, J->ldx);
}

/* tplvm__tri split across the tasks of ws's parallel hook when the work is large: X's columns
   (side 0) in blocks of 64, or its rows (side 1) in blocks of 96, a multiple of every MR.
   Columns, and rows, are independent, and each is computed as the serial code computes it. */
static void tplvm__tri_par(const tplvm__ws *ws, int side, int trans, int solve, int nt, int m,
                           const double *t, size_t ldt, double *x, size_t ldx) {
  tplvm__tri_job J;
  int T = ws->par ? TPLVM__MIN(TPLVM__MIN(ws->nws, ws->par->n_threads), 64) : 1, k,
      blk = side == 0 ? 64 : 96;
  if (T > m / blk) T = m / blk;
  if (T < 2 || (double)nt * nt * m < TPLVM__PAR_MIN_WORK) {
    tplvm__tri(ws, side, trans, solve, nt, m, t, ldt, x, ldx);
    return;
  }
  J.bounds[0] = 0;
  for (k = 1; k < T; ++k) J.bounds[k] = (int)((double)m * k / T) / blk * blk;
  J.bounds[T] = m;
  J.ws = ws;
  J.side = side;
  J.trans = trans;
  J.solve = solve;
  J.nt = nt;
  J.t = t;
  J.ldt = ldt;
  J.x = x;
  J.ldx = ldx;
  ws->par->run(tplvm__tri_task, &J, T, ws->par->user_data);
}

/* ------------------------------------------------------------------ */
/* Cholesky                                                            */
/* ------------------------------------------------------------------ */
static int tplvm__chol_base(int n, double *a, size_t lda) {
  int i, j;
  for (i = 0; i < n; ++i) {
    double *ai = a + (size_t)i * lda;
    double d;
    for (j = 0; j < i; ++j) {
      const double *aj = a + (size_t)j * lda;
      ai[j] = (ai[j] - tplvm__dot(j, ai, aj)) / aj[j];
    }
    d = ai[i] - tplvm__dot(i, ai, ai);
    if (!(d > 0.0 && d <= DBL_MAX)) return i + 1;
    ai[i] = sqrt(d);
  }
  return 0;
}

static int tplvm__chol_rec(const tplvm__ws *ws, int n, double *a, size_t lda) {
  int n1, n2, info;
  double *a21, *a22;
  if (n <= TPLVM__NB_CHOL) return tplvm__chol_base(n, a, lda);
  n1 = tplvm__split(n);
  n2 = n - n1;
  a21 = a + (size_t)n1 * lda;
  a22 = a21 + n1;
  info = tplvm__chol_rec(ws, n1, a, lda);
  if (info) return info;
  /* A21 <- A21 L11^{-T} */
  tplvm__tri_par(ws, 1, 1, 1, n1, n2, a, lda, a21, lda);
  /* A22 <- A22 - A21 A21^T (lower) */
  tplvm__gemm_core(ws, 0, 1, n2, n2, n1, -1.0, a21, lda, a21, lda, 1.0, a22, lda, 1);
  info = tplvm__chol_rec(ws, n2, a22, lda);
  return info ? info + n1 : 0;
}

static int tplvm__chol_lower(int n, double *a, size_t lda, const tplvm__la *la) {
  tplvm__ws ws;
  if (n <= 0) return 0;
  ws = tplvm__ws_la(la, n);
  return tplvm__chol_rec(&ws, n, a, lda);
}

/* ------------------------------------------------------------------ */
/* inverse from Cholesky factor                                        */
/* ------------------------------------------------------------------ */
/* in-place inverse of small lower-triangular matrix */
static void tplvm__trtri_base(const tplvm__ws *ws, int n, double *a, size_t lda) {
  double *tmp = ws->scr;
  int i, p, j;
  for (i = 0; i < n; ++i) {
    double *ai = a + (size_t)i * lda;
    double d = 1.0 / ai[i];
    for (j = 0; j < i; ++j) tmp[j] = 0.0;
    for (p = 0; p < i; ++p) tplvm__axpy(p + 1, ai[p], a + (size_t)p * lda, tmp);
    for (j = 0; j < i; ++j) ai[j] = -d * tmp[j];
    ai[i] = d;
  }
}

static void tplvm__trtri_rec(const tplvm__ws *ws, int n, double *a, size_t lda) {
  int n1, n2, i, j;
  double *a21, *a22;
  if (n <= TPLVM__NB_INV) {
    tplvm__trtri_base(ws, n, a, lda);
    return;
  }
  n1 = tplvm__split(n);
  n2 = n - n1;
  a21 = a + (size_t)n1 * lda;
  a22 = a21 + n1;
  tplvm__trtri_rec(ws, n1, a, lda);
  /* A21 <- -L22^{-1} A21 W11 */
  tplvm__tri_par(ws, 1, 0, 0, n1, n2, a, lda, a21, lda);
  tplvm__tri_par(ws, 0, 0, 1, n2, n1, a22, lda, a21, lda);
  for (i = 0; i < n2; ++i) {
    double *r = a21 + (size_t)i * lda;
    for (j = 0; j < n1; ++j) r[j] = -r[j];
  }
  tplvm__trtri_rec(ws, n2, a22, lda);
}

/* lower <- W^T W for small lower-triangular W, in place */
static void tplvm__lauum_base(const tplvm__ws *ws, int n, double *a, size_t lda) {
  double *tmp = ws->scr;
  int i, p, j;
  for (i = 0; i < n; ++i) {
    double *ai = a + (size_t)i * lda;
    double d = ai[i];
    for (j = 0; j <= i; ++j) tmp[j] = d * ai[j];
    for (p = i + 1; p < n; ++p) {
      const double *ap = a + (size_t)p * lda;
      tplvm__axpy(i + 1, ap[i], ap, tmp);
    }
    for (j = 0; j <= i; ++j) ai[j] = tmp[j];
  }
}

static void tplvm__lauum_rec(const tplvm__ws *ws, int n, double *a, size_t lda) {
  int n1, n2;
  double *a21, *a22;
  if (n <= TPLVM__NB_INV) {
    tplvm__lauum_base(ws, n, a, lda);
    return;
  }
  n1 = tplvm__split(n);
  n2 = n - n1;
  a21 = a + (size_t)n1 * lda;
  a22 = a21 + n1;
  tplvm__lauum_rec(ws, n1, a, lda);
  /* A11 += A21^T A21 (lower) */
  tplvm__gemm_core(ws, 1, 0, n1, n1, n2, 1.0, a21, lda, a21, lda, 1.0, a, lda, 1);
  /* A21 <- W22^T A21 */
  tplvm__tri_par(ws, 0, 1, 0, n2, n1, a22, lda, a21, lda);
  tplvm__lauum_rec(ws, n2, a22, lda);
}

static void tplvm__mirror_lower(int n, double *a, size_t lda) {
  int i0, j0, i, j;
  const int B = 32;
  for (i0 = 0; i0 < n; i0 += B) {
    int ie = TPLVM__MIN(n, i0 + B);
    for (j0 = 0; j0 <= i0; j0 += B) {
      int je = TPLVM__MIN(n, j0 + B);
      for (j = j0; j < je; ++j) {
        double *dst = a + (size_t)j * lda;
        for (i = TPLVM__MAX(i0, j + 1); i < ie; ++i) dst[i] = a[(size_t)i * lda + j];
      }
    }
  }
}

static void tplvm__chol_inverse(int n, double *a, size_t lda, const tplvm__la *la) {
  tplvm__ws ws;
  if (n <= 0) return;
  ws = tplvm__ws_la(la, n);
  tplvm__trtri_rec(&ws, n, a, lda);
  tplvm__lauum_rec(&ws, n, a, lda);
  tplvm__mirror_lower(n, a, lda);
}

/* ------------------------------------------------------------------ */
/* public BLAS-like entry points                                       */
/* ------------------------------------------------------------------ */
/* L X = B (trans=0) or L^T X = B (trans=1) in place; L n x n lower, B n x m; X's columns
   split across the tasks of a parallel hook when the work is large (tplvm__tri_par).
   work: tplvm__la_work_size(max(n, m)) doubles. */
static void tplvm__trsm_lower(int n, int m, const double *l, size_t ldl, double *b, size_t ldb,
                              int trans, const tplvm__la *la) {
  tplvm__ws ws;
  if (n <= 0 || m <= 0) return;
  ws = tplvm__ws_la(la, TPLVM__MAX(n, m));
  tplvm__tri_par(&ws, 0, trans ? 1 : 0, 1, n, m, l, ldl, b, ldb);
}

/* C = alpha op(A) op(B) + beta C; op(A) m x k, op(B) k x n.
   work: tplvm__la_work_size(max(m, n, k)) doubles. */
static void tplvm__gemm(int transa, int transb, int m, int n, int k, double alpha, const double *a,
                        size_t lda, const double *b, size_t ldb, double beta, double *c, size_t ldc,
                        const tplvm__la *la) {
  tplvm__ws ws;
  if (m <= 0 || n <= 0) return;
  ws = tplvm__ws_la(la, TPLVM__MAX(TPLVM__MAX(m, n), k));
  tplvm__gemm_core(&ws, transa ? 1 : 0, transb ? 1 : 0, m, n, k, alpha, a, lda, b, ldb, beta, c,
                   ldc, 0);
}

/* lower(C) = alpha A A^T + beta lower(C); A n x k.
   work: tplvm__la_work_size(max(n, k)) doubles. */
static void tplvm__syrk_lower(int n, int k, double alpha, const double *a, size_t lda, double beta,
                              double *c, size_t ldc, const tplvm__la *la) {
  tplvm__ws ws;
  if (n <= 0) return;
  ws = tplvm__ws_la(la, TPLVM__MAX(n, k));
  tplvm__gemm_core(&ws, 0, 1, n, n, k, alpha, a, lda, a, lda, beta, c, ldc, 1);
}

/* ---- dispatch ---- */

static int tplvm__la_chol(const tplvm__la *la, int n, double *a, size_t lda) {
#ifdef TPLVM_USE_OPENBLAS
  if (la->backend == TPLVM_BACKEND_OPENBLAS) {
    int nn = n, ld = (int)lda, info = 0, i;
    for (i = 0; i < n; ++i) { /* LAPACK stops at a NaN only by luck; check the input */
      if (!tplvm__all_finite(a + (size_t)i * lda, (size_t)i + 1)) return i + 1;
    }
    dpotrf_("U", &nn, a, &ld, &info);
    return info > 0 ? info : 0;
  }
#endif
  TPLVM__LA_COVERS(la, n);
  return tplvm__chol_lower(n, a, lda, la);
}

static void tplvm__la_inverse(const tplvm__la *la, int n, double *a, size_t lda) {
#ifdef TPLVM_USE_OPENBLAS
  if (la->backend == TPLVM_BACKEND_OPENBLAS) {
    int nn = n, ld = (int)lda, info = 0;
    dpotri_("U", &nn, a, &ld, &info);
    tplvm__mirror_lower(n, a, lda); /* blocked: a plain column walk costs a cache miss each */
    return;
  }
#endif
  TPLVM__LA_COVERS(la, n);
  tplvm__chol_inverse(n, a, lda, la);
}

static void tplvm__la_trsm(const tplvm__la *la, int trans, int n, int m, const double *l,
                           size_t ldl, double *b, size_t ldb) {
#ifdef TPLVM_USE_OPENBLAS
  if (la->backend == TPLVM_BACKEND_OPENBLAS) {
    cblas_dtrsm(CblasRowMajor, CblasLeft, CblasLower, trans ? CblasTrans : CblasNoTrans,
                CblasNonUnit, n, m, 1.0, l, (int)ldl, b, (int)ldb);
    return;
  }
#endif
  TPLVM__LA_COVERS(la, TPLVM__MAX(n, m));
  tplvm__trsm_lower(n, m, l, ldl, b, ldb, trans, la);
}

static void tplvm__la_gemm(const tplvm__la *la, int ta, int tb, int m, int n, int k, double alpha,
                           const double *a, size_t lda, const double *b, size_t ldb, double beta,
                           double *c, size_t ldc) {
#ifdef TPLVM_USE_OPENBLAS
  if (la->backend == TPLVM_BACKEND_OPENBLAS) {
    if (beta == 0.0) { /* BLAS may read C when beta = 0 on some builds: never let NaN in */
      int i, j;
      for (i = 0; i < m; ++i)
        for (j = 0; j < n; ++j) c[(size_t)i * ldc + j] = 0.0;
    }
    cblas_dgemm(CblasRowMajor, ta ? CblasTrans : CblasNoTrans, tb ? CblasTrans : CblasNoTrans, m, n,
                k, alpha, a, (int)lda, b, (int)ldb, beta, c, (int)ldc);
    return;
  }
#endif
  TPLVM__LA_COVERS(la, TPLVM__MAX(TPLVM__MAX(m, n), k));
  tplvm__gemm(ta, tb, m, n, k, alpha, a, lda, b, ldb, beta, c, ldc, la);
}

/* a holds the Cholesky factor of A (lower triangle): A^-1 into a and c = A^-1 b (b n x m).
   Only the lower triangle of A^-1 is promised: with OpenBLAS, dpotri and dsymm read and
   write that triangle alone, which spares the transposing copy of n^2 entries. */
static void tplvm__la_inverse_apply(const tplvm__la *la, int n, int m, double *a, size_t lda,
                                    const double *b, size_t ldb, double *c, size_t ldc) {
#ifdef TPLVM_USE_OPENBLAS
  if (la->backend == TPLVM_BACKEND_OPENBLAS) {
    int nn = n, ld = (int)lda, info = 0, i, j;
    dpotri_("U", &nn, a, &ld, &info);
    for (i = 0; i < n; ++i) /* as in tplvm__la_gemm: C is never read, whatever the build */
      for (j = 0; j < m; ++j) c[(size_t)i * ldc + j] = 0.0;
    cblas_dsymm(CblasRowMajor, CblasLeft, CblasLower, n, m, 1.0, a, (int)lda, b, (int)ldb, 0.0, c,
                (int)ldc);
    return;
  }
#endif
  tplvm__la_inverse(la, n, a, lda);
  tplvm__la_gemm(la, 0, 0, n, m, n, 1.0, a, lda, b, ldb, 0.0, c, ldc);
}

static void tplvm__la_syrk(const tplvm__la *la, int n, int k, double alpha, const double *a,
                           size_t lda, double beta, double *c, size_t ldc) {
#ifdef TPLVM_USE_OPENBLAS
  if (la->backend == TPLVM_BACKEND_OPENBLAS) {
    if (beta == 0.0) {
      int i, j;
      for (i = 0; i < n; ++i)
        for (j = 0; j <= i; ++j) c[(size_t)i * ldc + j] = 0.0;
    }
    cblas_dsyrk(CblasRowMajor, CblasLower, CblasNoTrans, n, k, alpha, a, (int)lda, beta, c,
                (int)ldc);
    return;
  }
#endif
  TPLVM__LA_COVERS(la, TPLVM__MAX(n, k));
  tplvm__syrk_lower(n, k, alpha, a, lda, beta, c, ldc, la);
}

/* ---- public wrappers: validate, take workspace from the context ---- */

/* Workspaces a context's parallel hook asks for: one per task (at most 64), or one. */
static int tplvm__ctx_nws(const tplvm_context *ctx) {
  const tplvm_parallel *p = ctx ? &ctx->parallel : NULL;
  if (!p || !p->run || p->n_threads <= 1) return 1;
  return p->n_threads < 64 ? p->n_threads : 64;
}

static tplvm_result tplvm__la_open(const tplvm_context *ctx, int n, tplvm__la *la) {
  tplvm_result r = tplvm__resolve_backend(ctx, n, &la->backend);
  la->work = NULL;
  la->dim = n;
  la->nws = tplvm__ctx_nws(ctx);
  la->par = la->nws > 1 ? &ctx->parallel : NULL;
  if (r < 0) return TPLVM__FAIL(ctx, r, "linalg: backend not available");
  if (la->backend != TPLVM_BACKEND_OPENBLAS) {
    la->work =
        (double *)tplvm__alloc(ctx, (size_t)la->nws * tplvm__la_work_size(n) * sizeof(double));
    if (!la->work) return TPLVM__FAIL(ctx, TPLVM_ERR_OUT_OF_MEMORY, "linalg: workspace");
  }
  return TPLVM_OK;
}

static void tplvm__la_close(const tplvm_context *ctx, tplvm__la *la) {
  tplvm__free(ctx, la->work);
  la->work = NULL;
}

/* Argument checks of the public calls; `what` names the call and the argument for the log (the
   code says which test failed). */
static tplvm_result tplvm__check_square(const tplvm_context *ctx, int n, const void *a, size_t lda,
                                        const char *what) {
  if (!a) return TPLVM__FAIL(ctx, TPLVM_ERR_NULL_ARGUMENT, what);
  if (n < 1) return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_SIZE, what);
  if (lda < (size_t)n) return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_STRIDE, what);
  if (!tplvm__size_ok((size_t)n, lda, 1)) return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_SIZE, what);
  return TPLVM_OK;
}

TPLVM_DEF tplvm_result tplvm_chol_factor(const tplvm_context *ctx, int n, tplvm_real *a, size_t lda,
                                         tplvm_chol_info *info) {
  tplvm__la la;
  int piv;
  tplvm_result r = tplvm__check_square(ctx, n, a, lda, "chol_factor: a");
  if (r < 0) return r;
  if ((r = tplvm__la_open(ctx, n, &la)) < 0) return r;
  piv = tplvm__la_chol(&la, n, a, lda);
  tplvm__la_close(ctx, &la);
  if (info) {
    info->failed_pivot = piv - 1;
    info->tries = 1;
    info->jitter = 0.0;
  }
  if (piv) return TPLVM__FAIL(ctx, TPLVM_ERR_NOT_PD, "chol: matrix not positive definite");
  return TPLVM_OK;
}

TPLVM_DEF tplvm_result tplvm_chol_factor_jitter(const tplvm_context *ctx, int n, tplvm_real *a,
                                                size_t lda, int max_tries, tplvm_chol_info *info) {
  tplvm__la la;
  double *copy, mean_diag = 0.0, jitter = 0.0;
  int i, j, t, piv = 0;
  tplvm_result r = tplvm__check_square(ctx, n, a, lda, "chol_factor_jitter: a");
  if (r < 0) return r;
  if (max_tries < 1) return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_MAX_TRIES, "chol: max_tries < 1");
  if ((r = tplvm__la_open(ctx, n, &la)) < 0) return r;
  copy = (double *)tplvm__alloc(ctx, (size_t)n * (size_t)n * sizeof(double));
  if (!copy) {
    tplvm__la_close(ctx, &la);
    return TPLVM__FAIL(ctx, TPLVM_ERR_OUT_OF_MEMORY, "chol: copy");
  }
  for (i = 0; i < n; ++i) {
    memcpy(copy + (size_t)i * n, a + (size_t)i * lda, ((size_t)i + 1) * sizeof(double));
    mean_diag += fabs(a[(size_t)i * lda + i]);
  }
  mean_diag /= n;
  if (!(mean_diag > 0.0)) mean_diag = 1.0;
  for (t = 0; t < max_tries; ++t) {
    if (t > 0) {
      jitter = (t == 1 ? 1e-10 : jitter * 10.0 / mean_diag) * mean_diag;
      for (i = 0; i < n; ++i) {
        memcpy(a + (size_t)i * lda, copy + (size_t)i * n, ((size_t)i + 1) * sizeof(double));
        a[(size_t)i * lda + i] += jitter;
      }
    }
    piv = tplvm__la_chol(&la, n, a, lda);
    if (!piv) break;
  }
  if (piv) { /* restore the input */
    for (i = 0; i < n; ++i)
      for (j = 0; j <= i; ++j) a[(size_t)i * lda + j] = copy[(size_t)i * n + j];
  }
  tplvm__free(ctx, copy);
  tplvm__la_close(ctx, &la);
  if (info) {
    info->failed_pivot = piv - 1;
    info->tries = t < max_tries ? t + 1 : max_tries;
    info->jitter = piv ? 0.0 : jitter;
  }
  if (piv) return TPLVM__FAIL(ctx, TPLVM_ERR_NOT_PD, "chol: not positive definite with jitter");
  if (jitter > 0.0) tplvm__log(ctx, TPLVM_LOG_WARN, TPLVM_OK, "chol: jitter added", __LINE__);
  return TPLVM_OK;
}

static tplvm_result tplvm__check_rect(const tplvm_context *ctx, int rows, int cols, const void *a,
                                      size_t lda, const char *what) {
  if (!a) return TPLVM__FAIL(ctx, TPLVM_ERR_NULL_ARGUMENT, what);
  if (rows < 1 || cols < 1) return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_SIZE, what);
  if (lda < (size_t)cols) return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_STRIDE, what);
  if (!tplvm__size_ok((size_t)rows, lda, 1)) return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_SIZE, what);
  return TPLVM_OK;
}

TPLVM_DEF tplvm_result tplvm_trsm_lower(const tplvm_context *ctx, int trans, int n, int m,
                                        const tplvm_real *l, size_t ldl, tplvm_real *b,
                                        size_t ldb) {
  tplvm__la la;
  tplvm_result r;
  if ((r = tplvm__check_square(ctx, n, l, ldl, "trsm_lower: l")) < 0) return r;
  if ((r = tplvm__check_rect(ctx, n, m, b, ldb, "trsm_lower: b")) < 0) return r;
  if (!tplvm__flag_ok(trans))
    return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_TRANSPOSE, "trsm: trans must be 0 or 1");
  if ((r = tplvm__la_open(ctx, n > m ? n : m, &la)) < 0) return r;
  tplvm__la_trsm(&la, trans, n, m, l, ldl, b, ldb);
  tplvm__la_close(ctx, &la);
  return TPLVM_OK;
}

TPLVM_DEF tplvm_result tplvm_chol_solve(const tplvm_context *ctx, int n, int m, const tplvm_real *l,
                                        size_t ldl, tplvm_real *b, size_t ldb) {
  tplvm__la la;
  tplvm_result r;
  if ((r = tplvm__check_square(ctx, n, l, ldl, "chol_solve: l")) < 0) return r;
  if ((r = tplvm__check_rect(ctx, n, m, b, ldb, "chol_solve: b")) < 0) return r;
  if ((r = tplvm__la_open(ctx, n > m ? n : m, &la)) < 0) return r;
  tplvm__la_trsm(&la, 0, n, m, l, ldl, b, ldb);
  tplvm__la_trsm(&la, 1, n, m, l, ldl, b, ldb);
  tplvm__la_close(ctx, &la);
  return TPLVM_OK;
}

static double tplvm__logdet_factor(int n, const double *l, size_t ldl) {
  double s = 0.0;
  int i;
  for (i = 0; i < n; ++i) s += log(l[(size_t)i * ldl + i]);
  return 2.0 * s;
}

TPLVM_DEF tplvm_result tplvm_chol_logdet(int n, const tplvm_real *l, size_t ldl,
                                         tplvm_real *logdet) {
  int i;
  tplvm_result r = tplvm__check_square(NULL, n, l, ldl, "chol_logdet: l");
  if (r < 0) return r;
  if (!logdet) return TPLVM_ERR_NULL_ARGUMENT;
  for (i = 0; i < n; ++i) {
    double d = l[(size_t)i * ldl + i];
    if (!(d > 0.0) || d > DBL_MAX) return TPLVM_ERR_NOT_PD;
  }
  *logdet = tplvm__logdet_factor(n, l, ldl);
  return TPLVM_OK;
}

TPLVM_DEF tplvm_result tplvm_chol_inverse(const tplvm_context *ctx, int n, tplvm_real *a,
                                          size_t lda) {
  tplvm__la la;
  int i;
  tplvm_result r = tplvm__check_square(ctx, n, a, lda, "chol_inverse: a");
  if (r < 0) return r;
  for (i = 0; i < n; ++i) {
    double d = a[(size_t)i * lda + i];
    if (!(d > 0.0) || d > DBL_MAX)
      return TPLVM__FAIL(ctx, TPLVM_ERR_NOT_PD, "inverse: factor has a non-positive diagonal");
  }
  if ((r = tplvm__la_open(ctx, n, &la)) < 0) return r;
  tplvm__la_inverse(&la, n, a, lda);
  tplvm__la_close(ctx, &la);
  return TPLVM_OK;
}

TPLVM_DEF tplvm_result tplvm_gemm(const tplvm_context *ctx, int transa, int transb, int m, int n,
                                  int k, tplvm_real alpha, const tplvm_real *a, size_t lda,
                                  const tplvm_real *b, size_t ldb, tplvm_real beta, tplvm_real *c,
                                  size_t ldc) {
  tplvm__la la;
  tplvm_result r;
  if (!tplvm__flag_ok(transa) || !tplvm__flag_ok(transb))
    return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_TRANSPOSE, "gemm: transa and transb must be 0 or 1");
  if ((r = tplvm__check_rect(ctx, transa ? k : m, transa ? m : k, a, lda, "gemm: a")) < 0) return r;
  if ((r = tplvm__check_rect(ctx, transb ? n : k, transb ? k : n, b, ldb, "gemm: b")) < 0) return r;
  if ((r = tplvm__check_rect(ctx, m, n, c, ldc, "gemm: c")) < 0) return r;
  if ((r = tplvm__la_open(ctx, TPLVM__MAX(TPLVM__MAX(m, n), k), &la)) < 0) return r;
  tplvm__la_gemm(&la, transa, transb, m, n, k, alpha, a, lda, b, ldb, beta, c, ldc);
  tplvm__la_close(ctx, &la);
  return TPLVM_OK;
}

TPLVM_DEF tplvm_result tplvm_syrk_lower(const tplvm_context *ctx, int n, int k, tplvm_real alpha,
                                        const tplvm_real *a, size_t lda, tplvm_real beta,
                                        tplvm_real *c, size_t ldc) {
  tplvm__la la;
  tplvm_result r;
  if ((r = tplvm__check_rect(ctx, n, k, a, lda, "syrk_lower: a")) < 0) return r;
  if ((r = tplvm__check_square(ctx, n, c, ldc, "syrk_lower: c")) < 0) return r;
  if ((r = tplvm__la_open(ctx, n > k ? n : k, &la)) < 0) return r;
  tplvm__la_syrk(&la, n, k, alpha, a, lda, beta, c, ldc);
  tplvm__la_close(ctx, &la);
  return TPLVM_OK;
}

/* ============================================================================================
   >>impl-kernels
   Evaluation works a row at a time: for point i and a run of m other points (stored
   transposed, q x m, so the inner loops are contiguous and vectorise), every node's values go
   into its own row of scratch, leaves first. Gradients run the tree backwards on the same rows
   (reverse mode), so no n x n x q temporary is ever formed.
   ============================================================================================ */

static int tplvm__kernel_nparams(const tplvm_kernel_node *nd) {
  tplvm_kernel_type t = nd->type;
  if (t == TPLVM_KERNEL_RBF_ARD) return 1 + nd->dims;
  return t == TPLVM_KERNEL_RBF ? 2 : (t == TPLVM_KERNEL_SUM || t == TPLVM_KERNEL_PRODUCT ? 0 : 1);
}

/* The kernel's RBF_ARD leaf (-1: none). */
static int tplvm__kernel_ard(const tplvm_kernel *k) {
  int i;
  for (i = 0; i < k->n_nodes; ++i)
    if (k->node[i].type == TPLVM_KERNEL_RBF_ARD) return i;
  return -1;
}

/* Whether a (valid) kernel takes inputs of q dimensions: its RBF_ARD leaf's, if any. */
static int tplvm__kernel_dims_ok(const tplvm_kernel *k, int q) {
  int t = tplvm__kernel_ard(k);
  return t < 0 || k->node[t].dims == q;
}

TPLVM_DEF void tplvm_kernel_init(tplvm_kernel *k) {
  if (k) memset(k, 0, sizeof *k);
}

static tplvm_result tplvm__kernel_add(tplvm_kernel *k, tplvm_kernel_type type, int a, int b,
                                      int dims, const double *values, int *node) {
  int np, i, idx;
  tplvm_kernel_node *nd, probe;
  if (!k) return TPLVM_ERR_NULL_ARGUMENT;
  probe.type = type;
  probe.dims = dims;
  np = tplvm__kernel_nparams(&probe);
  if (type == TPLVM_KERNEL_RBF_ARD && k->n_nodes > 0 && k->n_nodes <= TPLVM_KERNEL_MAX_NODES &&
      tplvm__kernel_ard(k) >= 0)
    return TPLVM_ERR_INVALID_KERNEL; /* one per kernel */
  if (k->n_nodes < 0 || k->n_nodes > TPLVM_KERNEL_MAX_NODES || k->n_params < 0 ||
      k->n_params > TPLVM_KERNEL_MAX_PARAMS)
    return TPLVM_ERR_INVALID_KERNEL;
  if (k->n_nodes >= TPLVM_KERNEL_MAX_NODES || k->n_params + np > TPLVM_KERNEL_MAX_PARAMS)
    return TPLVM_ERR_KERNEL_FULL;
  for (i = 0; i < np; ++i) /* the logarithm must stay where exp() is finite and positive */
    if (!(values[i] > 0.0) || values[i] > DBL_MAX || !(fabs(log(values[i])) < 700.0))
      return TPLVM_ERR_INVALID_HYPERPARAMETER;
  if (np == 0) {
    if (a < 0 || b < 0 || a >= k->n_nodes || b >= k->n_nodes || a == b)
      return TPLVM_ERR_INVALID_KERNEL;
    for (i = 0; i < k->n_nodes; ++i) /* each node feeds one parent only */
      if ((k->node[i].a == a || k->node[i].b == a || k->node[i].a == b || k->node[i].b == b) &&
          k->node[i].param < 0)
        return TPLVM_ERR_INVALID_KERNEL;
  }
  idx = k->n_nodes;
  nd = &k->node[idx];
  nd->type = type;
  nd->a = np ? -1 : a;
  nd->b = np ? -1 : b;
  nd->param = np ? k->n_params : -1;
  nd->dims = type == TPLVM_KERNEL_RBF_ARD ? dims : 0;
  for (i = 0; i < np; ++i) k->log_params[k->n_params + i] = log(values[i]);
  k->n_params += np;
  k->n_nodes++;
  if (node) *node = idx;
  return TPLVM_OK;
}

TPLVM_DEF tplvm_result tplvm_kernel_add_rbf(tplvm_kernel *k, tplvm_real variance,
                                            tplvm_real inv_width, int *node) {
  double v[2];
  v[0] = variance;
  v[1] = inv_width;
  return tplvm__kernel_add(k, TPLVM_KERNEL_RBF, -1, -1, 0, v, node);
}
TPLVM_DEF tplvm_result tplvm_kernel_add_rbf_ard(tplvm_kernel *k, tplvm_real variance, int dims,
                                                const tplvm_real *inv_widths, int *node) {
  double v[TPLVM_KERNEL_MAX_PARAMS];
  if (!k || !inv_widths) return TPLVM_ERR_NULL_ARGUMENT;
  if (dims < 1 || dims >= TPLVM_KERNEL_MAX_PARAMS) return TPLVM_ERR_KERNEL_FULL;
  v[0] = variance;
  memcpy(v + 1, inv_widths, (size_t)dims * sizeof(double));
  return tplvm__kernel_add(k, TPLVM_KERNEL_RBF_ARD, -1, -1, dims, v, node);
}
TPLVM_DEF tplvm_result tplvm_kernel_add_white(tplvm_kernel *k, tplvm_real precision, int *node) {
  return tplvm__kernel_add(k, TPLVM_KERNEL_WHITE, -1, -1, 0, &precision, node);
}
TPLVM_DEF tplvm_result tplvm_kernel_add_bias(tplvm_kernel *k, tplvm_real variance, int *node) {
  return tplvm__kernel_add(k, TPLVM_KERNEL_BIAS, -1, -1, 0, &variance, node);
}
TPLVM_DEF tplvm_result tplvm_kernel_add_linear(tplvm_kernel *k, tplvm_real variance, int *node) {
  return tplvm__kernel_add(k, TPLVM_KERNEL_LINEAR, -1, -1, 0, &variance, node);
}
TPLVM_DEF tplvm_result tplvm_kernel_add_sum(tplvm_kernel *k, int a, int b, int *node) {
  return tplvm__kernel_add(k, TPLVM_KERNEL_SUM, a, b, 0, NULL, node);
}
TPLVM_DEF tplvm_result tplvm_kernel_add_product(tplvm_kernel *k, int a, int b, int *node) {
  return tplvm__kernel_add(k, TPLVM_KERNEL_PRODUCT, a, b, 0, NULL, node);
}

TPLVM_DEF tplvm_result tplvm_kernel_init_rbf_white(tplvm_kernel *k, tplvm_real theta1,
                                                   tplvm_real theta2, tplvm_real theta3) {
  tplvm_kernel tmp;
  tplvm_result r;
  int a, b;
  if (!k) return TPLVM_ERR_NULL_ARGUMENT;
  tplvm_kernel_init(&tmp);
  if ((r = tplvm_kernel_add_rbf(&tmp, theta1, theta2, &a)) < 0) return r;
  if ((r = tplvm_kernel_add_white(&tmp, theta3, &b)) < 0) return r;
  if ((r = tplvm_kernel_add_sum(&tmp, a, b, NULL)) < 0) return r;
  *k = tmp;
  return TPLVM_OK;
}

TPLVM_DEF tplvm_result tplvm_kernel_validate(const tplvm_kernel *k) {
  int used[TPLVM_KERNEL_MAX_NODES];
  int i, np = 0;
  if (!k) return TPLVM_ERR_NULL_ARGUMENT;
  if (k->n_nodes < 1 || k->n_nodes > TPLVM_KERNEL_MAX_NODES || k->n_params < 0 ||
      k->n_params > TPLVM_KERNEL_MAX_PARAMS)
    return TPLVM_ERR_INVALID_KERNEL;
  memset(used, 0, sizeof used);
  for (i = 0; i < k->n_nodes; ++i) {
    const tplvm_kernel_node *nd = &k->node[i];
    int want = 0;
    if ((int)nd->type < 0 || nd->type >= TPLVM_KERNEL_TYPE_COUNT) return TPLVM_ERR_INVALID_KERNEL;
    if (nd->type == TPLVM_KERNEL_RBF_ARD &&
        (nd->dims < 1 || nd->dims >= TPLVM_KERNEL_MAX_PARAMS || tplvm__kernel_ard(k) != i))
      return TPLVM_ERR_INVALID_KERNEL; /* in range, and the only one */
    if (nd->type != TPLVM_KERNEL_RBF_ARD && nd->dims != 0) return TPLVM_ERR_INVALID_KERNEL;
    want = tplvm__kernel_nparams(nd);
    if (want) {
      if (nd->param != np || nd->a != -1 || nd->b != -1) return TPLVM_ERR_INVALID_KERNEL;
      np += want;
    } else {
      if (nd->param != -1 || nd->a < 0 || nd->b < 0 || nd->a >= i || nd->b >= i || nd->a == nd->b)
        return TPLVM_ERR_INVALID_KERNEL;
      used[nd->a]++;
      used[nd->b]++;
    }
  }
  if (np != k->n_params) return TPLVM_ERR_INVALID_KERNEL;
  for (i = 0; i < k->n_nodes - 1; ++i)
    if (used[i] != 1) return TPLVM_ERR_INVALID_KERNEL;
  if (used[k->n_nodes - 1] != 0) return TPLVM_ERR_INVALID_KERNEL;
  for (i = 0; i < np; ++i) /* exp must stay finite and positive */
    if (!(fabs(k->log_params[i]) < 700.0)) return TPLVM_ERR_NOT_FINITE;
  return TPLVM_OK;
}

/* What a kernel's row evaluation needs: natural hyperparameters and which inputs. */
typedef struct tplvm__kplan {
  double theta[TPLVM_KERNEL_MAX_PARAMS];
  int has_r2, has_dot;
  int rbfw, rbf_p, white_p; /* the kernel is RBF + WHITE: its parameters' first indices */
  int ard_p;                /* the RBF_ARD leaf's first parameter, -1: none */
} tplvm__kplan;

static void tplvm__kernel_plan(const tplvm_kernel *k, tplvm__kplan *p) {
  int i;
  p->has_r2 = p->has_dot = 0;
  p->rbfw = 0;
  p->rbf_p = p->white_p = p->ard_p = -1;
  for (i = 0; i < k->n_params; ++i) p->theta[i] = exp(k->log_params[i]);
  if ((i = tplvm__kernel_ard(k)) >= 0) p->ard_p = k->node[i].param;
  for (i = 0; i < k->n_nodes; ++i) {
    if (k->node[i].type == TPLVM_KERNEL_RBF) p->has_r2 = 1;
    if (k->node[i].type == TPLVM_KERNEL_LINEAR) p->has_dot = 1;
  }
  if (k->n_nodes == 3 && k->node[2].type == TPLVM_KERNEL_SUM) {
    const tplvm_kernel_node *a = &k->node[k->node[2].a], *b = &k->node[k->node[2].b];
    if (a->type == TPLVM_KERNEL_WHITE) {
      const tplvm_kernel_node *t = a;
      a = b;
      b = t;
    }
    if (a->type == TPLVM_KERNEL_RBF && b->type == TPLVM_KERNEL_WHITE) {
      p->rbfw = 1;
      p->rbf_p = a->param;
      p->white_p = b->param;
    }
  }
}

/* Doubles of scratch per column for row evaluation: node values, adjoints, r2, dot, three
   coefficient rows. */
static size_t tplvm__kernel_scratch(const tplvm_kernel *k) { return 2u * (size_t)k->n_nodes + 5u; }

/* One row of node values: point x_i against m columns. A WHITE node, and any product with
   one, is zero off the diagonal, so it is kept as a single value (bit t of diag_only, value
   dval[t]) and never written out, except at the root. */
typedef struct tplvm__krow {
  double *val;      /* n_nodes x m: node t at val + t*m */
  double *r2, *dot; /* m each: squared distances, dot products */
  int m, diag;      /* columns; the column of x_i itself (-1: none) */
  unsigned diag_only;
  double dval[TPLVM_KERNEL_MAX_NODES];
  const double *vp[TPLVM_KERNEL_MAX_NODES]; /* node t's values: its own row, or a child's row
                                               when a SUM adds nothing but a diagonal off m */
  const double *xi, *yt; /* the row's point (coordinate c at xi[c xs]) and columns (yt[c ldt]) */
  size_t xs, ldt;
  int q;
} tplvm__krow;

/* Fill row->val for point xi (coordinate c at xi[c*xs]) against columns yt[c*ldt + j]. */
static void tplvm__kernel_row(const tplvm_kernel *k, const tplvm__kplan *p, int q, const double *xi,
                              size_t xs, const double *yt, size_t ldt, tplvm__krow *row) {
  int t, c, j, m = row->m, dg = row->diag >= 0 && row->diag < m ? row->diag : -1;
  double *TPLVM__RESTRICT r2 = row->r2, *TPLVM__RESTRICT dot = row->dot;
  row->diag_only = 0;
  row->xi = xi;
  row->xs = xs;
  row->yt = yt;
  row->ldt = ldt;
  row->q = q;
  if (p->has_r2) { /* three coordinates per pass (latent spaces are mostly 2-3-D), then one */
    for (j = 0; j < m; ++j) r2[j] = 0.0;
    for (c = 0; c + 3 <= q; c += 3) {
      const double *TPLVM__RESTRICT t0 = yt + (size_t)c * ldt, *t1 = t0 + ldt, *t2 = t1 + ldt;
      double x0 = xi[(size_t)c * xs], x1 = xi[(size_t)(c + 1) * xs], x2 = xi[(size_t)(c + 2) * xs];
      for (j = 0; j < m; ++j) {
        double e0 = x0 - t0[j], e1 = x1 - t1[j], e2 = x2 - t2[j];
        r2[j] += (e0 * e0 + e1 * e1) + e2 * e2;
      }
    }
    for (; c < q; ++c) {
      const double *TPLVM__RESTRICT tc = yt + (size_t)c * ldt;
      double xc = xi[(size_t)c * xs];
      for (j = 0; j < m; ++j) r2[j] += (xc - tc[j]) * (xc - tc[j]);
    }
  }
  if (p->has_dot) {
    for (c = 0; c < q; ++c) {
      const double *TPLVM__RESTRICT tc = yt + (size_t)c * ldt;
      double xc = xi[(size_t)c * xs];
      if (c == 0) {
        for (j = 0; j < m; ++j) dot[j] = xc * tc[j];
      } else {
        for (j = 0; j < m; ++j) dot[j] += xc * tc[j];
      }
    }
  }
  for (t = 0; t < k->n_nodes; ++t) {
    const tplvm_kernel_node *nd = &k->node[t];
    double *TPLVM__RESTRICT v = row->val + (size_t)t * m;
    const double *th = nd->param >= 0 ? p->theta + nd->param : NULL;
    row->vp[t] = v;
    switch (nd->type) {
      case TPLVM_KERNEL_RBF: tplvm__exp_scaled(r2, -0.5 * th[1], th[0], v, m); break;
      case TPLVM_KERNEL_RBF_ARD: /* its own weighted distances, then their exponentials */
        for (j = 0; j < m; ++j) v[j] = 0.0;
        for (c = 0; c < q; ++c) {
          const double *TPLVM__RESTRICT tc = yt + (size_t)c * ldt;
          double xc = xi[(size_t)c * xs], wc = th[1 + c];
          for (j = 0; j < m; ++j) v[j] += wc * (xc - tc[j]) * (xc - tc[j]);
        }
        tplvm__exp_scaled(v, -0.5, th[0], v, m);
        break;
      case TPLVM_KERNEL_WHITE:
        row->diag_only |= 1u << t;
        row->dval[t] = dg >= 0 ? 1.0 / th[0] : 0.0;
        break;
      case TPLVM_KERNEL_BIAS:
        for (j = 0; j < m; ++j) v[j] = th[0];
        break;
      case TPLVM_KERNEL_LINEAR:
        for (j = 0; j < m; ++j) v[j] = th[0] * dot[j];
        break;
      case TPLVM_KERNEL_SUM:
      case TPLVM_KERNEL_PRODUCT: {
        int sum = nd->type == TPLVM_KERNEL_SUM, da = (row->diag_only >> nd->a) & 1u,
            db = (row->diag_only >> nd->b) & 1u;
        const double *va = row->vp[nd->a], *vb = row->vp[nd->b];
        if (da && db) {
          row->diag_only |= 1u << t;
          row->dval[t] = sum ? row->dval[nd->a] + row->dval[nd->b]
                             : row->dval[nd->a] * row->dval[nd->b];
        } else if (da || db) {
          const double *full = da ? vb : va;
          double d = row->dval[da ? nd->a : nd->b];
          if (sum && (dg < 0 || d == 0.0)) {
            row->vp[t] = full; /* nothing to add in these columns: share the row */
          } else if (sum) {
            memcpy(v, full, (size_t)m * sizeof(double));
            v[dg] += d;
          } else {
            row->diag_only |= 1u << t;
            row->dval[t] = dg >= 0 ? d * full[dg] : 0.0;
          }
        } else if (sum) {
          for (j = 0; j < m; ++j) v[j] = va[j] + vb[j];
        } else {
          for (j = 0; j < m; ++j) v[j] = va[j] * vb[j];
        }
      } break;
      default: break;
    }
  }
  t = k->n_nodes - 1;
  if ((row->diag_only >> t) & 1u) { /* the root is read by callers: write it out */
    double *v = row->val + (size_t)t * m;
    for (j = 0; j < m; ++j) v[j] = 0.0;
    if (dg >= 0) v[dg] = row->dval[t];
  }
}

static const double *tplvm__krow_root(const tplvm_kernel *k, const tplvm__krow *row) {
  return row->vp[k->n_nodes - 1];
}

static void tplvm__transpose(int rows, int cols, const double *a, size_t lda, double *at,
                             size_t ldat) {
  int i, c;
  for (i = 0; i < rows; ++i)
    for (c = 0; c < cols; ++c) at[(size_t)c * ldat + i] = a[(size_t)i * lda + c];
}

static void tplvm__krow_init(const tplvm_kernel *k, int n, double *scr, tplvm__krow *row) {
  row->val = scr;
  row->r2 = scr + (size_t)k->n_nodes * n;
  row->dot = row->r2 + n;
}

/* Row i of RBF + WHITE written straight into kmat (columns 0..i): squared distances, then
   their exponentials in place, then the noise on the diagonal. */
static void tplvm__rbfw_row(const tplvm__kplan *p, int n, int q, const double *xt, int i,
                            double *TPLVM__RESTRICT kr) {
  int j, c;
  for (j = 0; j <= i; ++j) kr[j] = 0.0;
  for (c = 0; c < q; ++c) {
    const double *TPLVM__RESTRICT tc = xt + (size_t)c * n;
    double xc = tc[i];
    for (j = 0; j <= i; ++j) kr[j] += (xc - tc[j]) * (xc - tc[j]);
  }
  tplvm__exp_scaled(kr, -0.5 * p->theta[p->rbf_p + 1], p->theta[p->rbf_p], kr, i + 1);
  kr[i] += 1.0 / p->theta[p->white_p];
}

/* Lower triangle of K(X,X) (and the mirror when full); xt is q x n. */
static void tplvm__kernel_sym(const tplvm_kernel *k, const tplvm__kplan *p, int n, int q,
                              const double *xt, double *kmat, size_t ldk, int full, double *scr) {
  int i, j;
  tplvm__krow row;
  if (p->rbfw) {
    for (i = 0; i < n; ++i) {
      double *kr = kmat + (size_t)i * ldk;
      tplvm__rbfw_row(p, n, q, xt, i, kr);
      if (full)
        for (j = 0; j < i; ++j) kmat[(size_t)j * ldk + i] = kr[j];
    }
    return;
  }
  tplvm__krow_init(k, n, scr, &row);
  for (i = 0; i < n; ++i) {
    const double *root;
    row.m = i + 1;
    row.diag = i;
    tplvm__kernel_row(k, p, q, xt + i, (size_t)n, xt, (size_t)n, &row);
    root = tplvm__krow_root(k, &row);
    memcpy(kmat + (size_t)i * ldk, root, ((size_t)i + 1) * sizeof(double));
    if (full)
      for (j = 0; j < i; ++j) kmat[(size_t)j * ldk + i] = root[j];
  }
}

/* Reverse mode over one evaluated row. adj_root (row->m entries) is the adjoint of the root;
   a SUM passes its adjoint row to both children unchanged (shared, not copied), a PRODUCT
   writes its children's into their own rows of adj (n_nodes x m), diagonal-only nodes need
   theirs at the diagonal only. Leaves leave per-column coefficients: the derivative of the
   weighted row with respect to the row's own point x_i is sum_j ca_j (x_i - x_j) + cb_j x_j
   (ca from RBF leaves, cb from LINEAR ones); the RBF_ARD leaf leaves cw, whose share in
   dimension c is w_c cw_j (x_ic - x_jc) (tplvm__ca_dim). dtheta (optional) is added to.
   Returns bit 0 when ca was written, bit 1 when cb was, bit 2 when cw was. */
static int tplvm__kernel_row_reverse(const tplvm_kernel *k, const tplvm__kplan *p,
                                     const tplvm__krow *row, double *adj_root, double *adj,
                                     double *ca, double *cb, double *cw, double *dtheta) {
  int j, t, nn = k->n_nodes, m = row->m, dg = row->diag >= 0 && row->diag < m ? row->diag : -1;
  int has = 0;
  double *adjp[TPLVM_KERNEL_MAX_NODES], adiag[TPLVM_KERNEL_MAX_NODES];
  adjp[nn - 1] = adj_root;
  adiag[nn - 1] = dg >= 0 ? adj_root[dg] : 0.0;
  for (t = nn - 1; t >= 0; --t) {
    const tplvm_kernel_node *nd = &k->node[t];
    const double *TPLVM__RESTRICT v = row->vp[t];
    const double *th = nd->param >= 0 ? p->theta + nd->param : NULL;
    double s0 = 0.0, s1 = 0.0;
    if (((row->diag_only >> t) & 1u) && t != nn - 1) adjp[t] = NULL; /* adiag[t] only */
    switch (nd->type) {
      case TPLVM_KERNEL_SUM:
        adiag[nd->a] = adiag[nd->b] = adiag[t];
        adjp[nd->a] = adjp[nd->b] = adjp[t];
        break;
      case TPLVM_KERNEL_PRODUCT: {
        int da = (row->diag_only >> nd->a) & 1u, db = (row->diag_only >> nd->b) & 1u, u, ch[2];
        const double *va = row->vp[nd->a], *vb = row->vp[nd->b];
        double ea = da ? row->dval[nd->a] : (dg >= 0 ? va[dg] : 0.0);
        double eb = db ? row->dval[nd->b] : (dg >= 0 ? vb[dg] : 0.0);
        adiag[nd->a] = adiag[t] * eb;
        adiag[nd->b] = adiag[t] * ea;
        if (!da && !db) {
          double *TPLVM__RESTRICT aa = adj + (size_t)nd->a * m;
          double *TPLVM__RESTRICT ab = adj + (size_t)nd->b * m;
          const double *TPLVM__RESTRICT at = adjp[t];
          for (j = 0; j < m; ++j) {
            aa[j] = at[j] * vb[j];
            ab[j] = at[j] * va[j];
          }
          adjp[nd->a] = aa;
          adjp[nd->b] = ab;
          break;
        }
        /* the product is diagonal-only: a full child sees its diagonal only */
        ch[0] = nd->a;
        ch[1] = nd->b;
        for (u = 0; u < 2; ++u) {
          double *TPLVM__RESTRICT r = adj + (size_t)ch[u] * m;
          if ((row->diag_only >> ch[u]) & 1u) continue;
          for (j = 0; j < m; ++j) r[j] = 0.0;
          if (dg >= 0) r[dg] = adiag[ch[u]];
          adjp[ch[u]] = r;
        }
      } break;
      case TPLVM_KERNEL_RBF: {
        /* d/d ln theta1 = k, d/d ln theta2 = -theta2/2 r^2 k, d/dx_i = -theta2 (x_i - x_j) k */
        const double *TPLVM__RESTRICT at = adjp[t];
        const double *TPLVM__RESTRICT r2 = row->r2;
        double mg = -th[1];
        if (!(has & 1)) {
          for (j = 0; j < m; ++j) {
            double av = at[j] * v[j];
            s0 += av;
            s1 += av * r2[j];
            ca[j] = mg * av;
          }
          has |= 1;
        } else {
          for (j = 0; j < m; ++j) {
            double av = at[j] * v[j];
            s0 += av;
            s1 += av * r2[j];
            ca[j] += mg * av;
          }
        }
        if (dtheta) {
          dtheta[nd->param] += s0;
          dtheta[nd->param + 1] += -0.5 * th[1] * s1;
        }
      } break;
      case TPLVM_KERNEL_RBF_ARD: {
        /* d/d ln theta1 = k, d/d ln w_c = -w_c/2 (x_c - x'_c)^2 k,
           d/dx_ic = -w_c (x_ic - x_jc) k: cw_j = -a_j k_j */
        const double *TPLVM__RESTRICT at = adjp[t];
        int c;
        for (j = 0; j < m; ++j) {
          cw[j] = -at[j] * v[j];
          s0 += at[j] * v[j];
        }
        has |= 4;
        if (dtheta) {
          dtheta[nd->param] += s0;
          for (c = 0; c < row->q; ++c) {
            const double *TPLVM__RESTRICT tc = row->yt + (size_t)c * row->ldt;
            double xc = row->xi[(size_t)c * row->xs], sc = 0.0;
            for (j = 0; j < m; ++j) sc -= cw[j] * (xc - tc[j]) * (xc - tc[j]);
            dtheta[nd->param + 1 + c] += -0.5 * th[1 + c] * sc;
          }
        }
      } break;
      case TPLVM_KERNEL_WHITE: /* d(1/theta3)/d ln theta3 = -1/theta3 */
        if (dtheta) dtheta[nd->param] -= adiag[t] * row->dval[t];
        break;
      case TPLVM_KERNEL_BIAS:
        if (dtheta) {
          const double *TPLVM__RESTRICT at = adjp[t];
          for (j = 0; j < m; ++j) s0 += at[j];
          dtheta[nd->param] += s0 * th[0];
        }
        break;
      case TPLVM_KERNEL_LINEAR: {
        const double *TPLVM__RESTRICT at = adjp[t];
        if (!(has & 2)) {
          for (j = 0; j < m; ++j) cb[j] = 0.0;
          has |= 2;
        }
        for (j = 0; j < m; ++j) {
          s0 += at[j] * v[j];
          cb[j] += at[j] * th[0];
        }
        if (dtheta) dtheta[nd->param] += s0;
      } break;
      default: break;
    }
  }
  return has;
}

/* The coefficients of dimension c after a reverse pass that returned has: ca (isotropic RBF
   leaves) plus w_c cw (the RBF_ARD leaf), in tmp (m) when both or only cw; NULL: neither. */
static const double *tplvm__ca_dim(const tplvm__kplan *p, int has, int c, int m, const double *ca,
                                   const double *cw, double *tmp) {
  double wc;
  int j;
  if (!(has & 4)) return (has & 1) ? ca : NULL;
  wc = p->theta[p->ard_p + 1 + c];
  if (has & 1)
    for (j = 0; j < m; ++j) tmp[j] = ca[j] + wc * cw[j];
  else
    for (j = 0; j < m; ++j) tmp[j] = wc * cw[j];
  return tmp;
}

/* The eight partial sums (lanes) of the loops below, added in a fixed order. */
static double tplvm__lanes_sum(const double *a) {
  return ((a[0] + a[4]) + (a[2] + a[6])) + ((a[1] + a[5]) + (a[3] + a[7]));
}

/* sum_j e_j with e_j = a_j (x - t_j), and d_j -= e_j, for j < m. Eight partial sums (lanes)
   rather than one: an in-order sum cannot be vectorised, and its chain of dependent additions
   held the whole gradient contraction to one addition per cycle latency. */
static double tplvm__pair_contract(int m, const double *TPLVM__RESTRICT a, double x,
                                   const double *TPLVM__RESTRICT t, double *TPLVM__RESTRICT d) {
  double acc[8] = {0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0};
  int j = 0, u;
  for (; j + 8 <= m; j += 8)
    for (u = 0; u < 8; ++u) {
      double e = a[j + u] * (x - t[j + u]);
      acc[u] += e;
      d[j + u] -= e;
    }
  for (u = 0; j < m; ++j, ++u) {
    double e = a[j] * (x - t[j]);
    acc[u] += e;
    d[j] -= e;
  }
  return tplvm__lanes_sum(acc);
}

/* The paper's kernel, RBF + WHITE, without node rows or adjoint rows. Same contractions and
   conventions as tplvm__kernel_grad_sym; the row loops leave the sums for dtheta in eight
   lanes each, s0 = sum w_ij k_ij and s1 = sum w_ij k_ij r_ij^2 over j < i, and
   sdiag = sum g_ii. */
#define TPLVM__RBFW_BLOCK 256

#ifdef TPLVM__SIMD_AVX512
/* g symmetric (lower triangle read), dxt given, q <= 4: one pass over each row, everything in
   registers. */
static void tplvm__rbfw_rows_fused(const tplvm__kplan *p, int n, int q, const double *xt,
                                   const double *g, size_t ldg, int i0, int i1, double *dxt,
                                   double *s0, double *s1, double *sdiag) {
  const double th2 = p->theta[p->rbf_p + 1];
  const __m512d vh = _mm512_set1_pd(-0.5 * th2), v1 = _mm512_set1_pd(p->theta[p->rbf_p]);
  const __m512d m2 = _mm512_set1_pd(-2.0 * th2), two = _mm512_set1_pd(2.0);
  __m512d a0 = _mm512_setzero_pd(), a1 = a0;
  double lane[8];
  int i, j0, c;
  for (i = i0; i < i1; ++i) { /* rows i0 .. i1 - 1 */
    const double *gi = g + (size_t)i * ldg;
    __m512d xi[4], acc[4];
    for (c = 0; c < q; ++c) {
      xi[c] = _mm512_set1_pd(xt[(size_t)c * n + i]);
      acc[c] = _mm512_setzero_pd();
    }
    for (j0 = 0; j0 < i; j0 += 8) {
      __mmask8 mk = (__mmask8)(i - j0 >= 8 ? 0xFF : (1u << (i - j0)) - 1u);
      __m512d d[4], r2 = _mm512_setzero_pd(), w, ca;
      for (c = 0; c < q; ++c) {
        d[c] = _mm512_sub_pd(xi[c], _mm512_maskz_loadu_pd(mk, xt + (size_t)c * n + j0));
        r2 = _mm512_fmadd_pd(d[c], d[c], r2);
      }
      w = _mm512_mul_pd(_mm512_mul_pd(v1, tplvm__exp8(_mm512_mul_pd(vh, r2))),
                        _mm512_maskz_loadu_pd(mk, gi + j0)); /* g_ij k_ij; 0 off the row */
      a0 = _mm512_fmadd_pd(two, w, a0);
      a1 = _mm512_fmadd_pd(_mm512_mul_pd(two, w), r2, a1);
      ca = _mm512_mul_pd(m2, w); /* d k_ij / d x_i = -theta2 (x_i - x_j) k_ij, times 2 g_ij */
      for (c = 0; c < q; ++c) {
        double *dc = dxt + (size_t)c * n + j0;
        __m512d e = _mm512_mul_pd(ca, d[c]);
        acc[c] = _mm512_add_pd(acc[c], e);
        _mm512_mask_storeu_pd(dc, mk, _mm512_sub_pd(_mm512_maskz_loadu_pd(mk, dc), e));
      }
    }
    for (c = 0; c < q; ++c) {
      _mm512_storeu_pd(lane, acc[c]);
      dxt[(size_t)c * n + i] += tplvm__lanes_sum(lane);
    }
    *sdiag += gi[i];
  }
  _mm512_storeu_pd(s0, a0);
  _mm512_storeu_pd(s1, a1);
}
#endif

/* Any g and q, dxt optional: blocks of columns small enough for L1 (squared distances, their
   exponentials, then the weights' sums and the pair terms). scr: 2 min(n, BLOCK) doubles. */
static void tplvm__rbfw_rows_blocked(const tplvm__kplan *p, int n, int q, const double *xt,
                                     const double *g, size_t ldg, int lower_sym, double *dxt,
                                     double *s0, double *s1, double *sdiag, double *scr) {
  const double th1 = p->theta[p->rbf_p], th2 = p->theta[p->rbf_p + 1];
  double *TPLVM__RESTRICT r2 = scr, *TPLVM__RESTRICT wv =
                                        scr + (n < TPLVM__RBFW_BLOCK ? n : TPLVM__RBFW_BLOCK);
  int i, j0, b, u, c;
  for (i = 0; i < n; ++i) {
    const double *gi = g + (size_t)i * ldg;
    for (j0 = 0; j0 < i; j0 += TPLVM__RBFW_BLOCK) {
      int nb = i - j0 < TPLVM__RBFW_BLOCK ? i - j0 : TPLVM__RBFW_BLOCK;
      for (b = 0; b < nb; ++b) r2[b] = 0.0;
      for (c = 0; c < q; ++c) {
        const double *TPLVM__RESTRICT tc = xt + (size_t)c * n + j0;
        double xc = xt[(size_t)c * n + i];
        for (b = 0; b < nb; ++b) r2[b] += (xc - tc[b]) * (xc - tc[b]);
      }
      tplvm__exp_scaled(r2, -0.5 * th2, th1, wv, nb);
      if (lower_sym) {
        for (b = 0; b < nb; ++b) wv[b] *= 2.0 * gi[j0 + b];
      } else {
        for (b = 0; b < nb; ++b) wv[b] *= gi[j0 + b] + g[(size_t)(j0 + b) * ldg + i];
      }
      for (b = 0; b + 8 <= nb; b += 8) /* lanes: see tplvm__pair_contract */
        for (u = 0; u < 8; ++u) {
          s0[u] += wv[b + u];
          s1[u] += wv[b + u] * r2[b + u];
        }
      for (u = 0; b < nb; ++b, ++u) {
        s0[u] += wv[b];
        s1[u] += wv[b] * r2[b];
      }
      if (!dxt) continue;
      for (b = 0; b < nb; ++b) wv[b] *= -th2; /* d k_ij / d x_i = -theta2 (x_i - x_j) k_ij */
      for (c = 0; c < q; ++c) {
        double *TPLVM__RESTRICT dc = dxt + (size_t)c * n;
        dc[i] +=
            tplvm__pair_contract(nb, wv, xt[(size_t)c * n + i], xt + (size_t)c * n + j0, dc + j0);
      }
    }
    *sdiag += gi[i];
  }
}

/* RBF + WHITE's parameter gradient from the contraction's lanes s0 = sum w k, s1 = sum w k r^2
   and sdiag = sum g_ii, into dtheta (its 3 entries overwritten). */
static void tplvm__rbfw_dtheta(const tplvm__kplan *p, const double *s0, const double *s1,
                               double sdiag, double *dtheta) {
  const double th1 = p->theta[p->rbf_p], th2 = p->theta[p->rbf_p + 1];
  memset(dtheta, 0, 3 * sizeof(double));
  dtheta[p->rbf_p] = tplvm__lanes_sum(s0) + th1 * sdiag;    /* d / d ln theta1: sum w k */
  dtheta[p->rbf_p + 1] = -0.5 * th2 * tplvm__lanes_sum(s1); /* d / d ln theta2 */
  dtheta[p->white_p] = -sdiag / p->theta[p->white_p];       /* d (1/theta3) / d ln theta3 */
}

static void tplvm__rbfw_grad_sym(const tplvm__kplan *p, int n, int q, const double *xt,
                                 const double *g, size_t ldg, int lower_sym, double *dxt,
                                 double *dtheta, double *scr) {
  double s0[8] = {0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0}, s1[8], sdiag = 0.0;
  memcpy(s1, s0, sizeof s1);
  if (dxt) memset(dxt, 0, (size_t)q * n * sizeof(double));
#ifdef TPLVM__SIMD_AVX512
  if (lower_sym && dxt && q <= 4)
    tplvm__rbfw_rows_fused(p, n, q, xt, g, ldg, 0, n, dxt, s0, s1, &sdiag);
  else
#endif
    tplvm__rbfw_rows_blocked(p, n, q, xt, g, ldg, lower_sym, dxt, s0, s1, &sdiag, scr);
  if (dtheta) tplvm__rbfw_dtheta(p, s0, s1, sdiag, dtheta);
}

/* Gradient contractions for K(X,X) with weights from g: w_ij = g_ij + g_ji (j < i), g_ii.
   lower_sym: g is symmetric and only its lower triangle is read (w_ij = 2 g_ij).
   dxt (q x n, may be NULL) and dtheta (may be NULL) are overwritten. Rows j <= i only: the
   pair's share for x_j is the mirror image of x_i's. */
static void tplvm__kernel_grad_sym(const tplvm_kernel *k, const tplvm__kplan *p, int n, int q,
                                   const double *xt, const double *g, size_t ldg, int lower_sym,
                                   double *dxt, double *dtheta, double *scr) {
  int i, j, c, nn = k->n_nodes;
  double *adj, *ca, *cb, *cw;
  tplvm__krow row;
  if (p->rbfw) { /* the paper's kernel: its own loops, no node or adjoint rows */
    tplvm__rbfw_grad_sym(p, n, q, xt, g, ldg, lower_sym, dxt, dtheta, scr);
    return;
  }
  adj = scr + (size_t)nn * n;
  ca = adj + (size_t)nn * n + 2u * (size_t)n;
  cb = ca + n;
  cw = cb + n;
  tplvm__krow_init(k, n, scr, &row);
  row.r2 = adj + (size_t)nn * n;
  row.dot = row.r2 + n;
  if (dxt) memset(dxt, 0, (size_t)q * n * sizeof(double));
  if (dtheta) memset(dtheta, 0, (size_t)k->n_params * sizeof(double));
  for (i = 0; i < n; ++i) {
    int m = i + 1, has;
    const double *gi = g + (size_t)i * ldg;
    double *root_adj = adj + (size_t)(nn - 1) * m;
    row.m = m;
    row.diag = i;
    tplvm__kernel_row(k, p, q, xt + i, (size_t)n, xt, (size_t)n, &row);
    if (lower_sym) {
      for (j = 0; j < i; ++j) root_adj[j] = 2.0 * gi[j];
    } else {
      for (j = 0; j < i; ++j) root_adj[j] = gi[j] + g[(size_t)j * ldg + i];
    }
    root_adj[i] = gi[i];
    has = tplvm__kernel_row_reverse(k, p, &row, root_adj, adj, ca, cb, cw, dtheta);
    if (!dxt) continue;
    /* x_i gets sum_j ca_j (x_i - x_j) + cb_j x_j (j < i); x_j gets the mirror image;
       the diagonal linear term gives 2 cb_i x_i. */
    for (c = 0; c < q; ++c) {
      const double *TPLVM__RESTRICT tc = xt + (size_t)c * n;
      double *TPLVM__RESTRICT dc = dxt + (size_t)c * n;
      double xc = tc[i], sacc = 0.0;
      const double *cc = tplvm__ca_dim(p, has, c, i, ca, cw, row.r2);
      if (cc) sacc = tplvm__pair_contract(i, cc, xc, tc, dc);
      if (has & 2) {
        for (j = 0; j < i; ++j) {
          sacc += cb[j] * tc[j];
          dc[j] += cb[j] * xc;
        }
        sacc += 2.0 * cb[i] * xc;
      }
      dc[i] += sacc;
    }
  }
}

/* Value row of k(x, x_j) over the m points yt (q x m) with its gradient contraction:
   dx (q) = sum_j w_j d k(x, x_j) / dx. row must be initialised for m columns; adj, ca, cb, cw
   are n_nodes x m, m, m and m scratch. */
static void tplvm__kernel_cross_grad(const tplvm_kernel *k, const tplvm__kplan *p, int q,
                                     const double *x, const double *yt, tplvm__krow *row,
                                     const double *w, double *adj, double *ca, double *cb,
                                     double *cw, double *dx) {
  int m = row->m, j, c, has;
  double *root_adj = adj + (size_t)(k->n_nodes - 1) * m;
  memcpy(root_adj, w, (size_t)m * sizeof(double));
  has = tplvm__kernel_row_reverse(k, p, row, root_adj, adj, ca, cb, cw, NULL);
  for (c = 0; c < q; ++c) {
    const double *tc = yt + (size_t)c * m;
    double sacc = 0.0, sw = 0.0;
    if (has & 1)
      for (j = 0; j < m; ++j) sacc += ca[j] * (x[c] - tc[j]);
    if (has & 2)
      for (j = 0; j < m; ++j) sacc += cb[j] * tc[j];
    if (has & 4) {
      for (j = 0; j < m; ++j) sw += cw[j] * (x[c] - tc[j]);
      sacc += p->theta[p->ard_p + 1 + c] * sw;
    }
    dx[c] = sacc;
  }
}

/* d k(x, x) / dx for one point (q): twice the first-argument derivative (k is symmetric). */
static void tplvm__kernel_self_grad(const tplvm_kernel *k, const tplvm__kplan *p, int q,
                                    const double *x, double *dx) {
  double val[TPLVM_KERNEL_MAX_NODES], adj[TPLVM_KERNEL_MAX_NODES], r2, dot, ca, cb, cw, one = 1.0;
  int c, has;
  tplvm__krow row;
  row.val = val;
  row.r2 = &r2;
  row.dot = &dot;
  row.m = 1;
  row.diag = 0;
  tplvm__kernel_row(k, p, q, x, 1, x, 1, &row);
  adj[k->n_nodes - 1] = one;
  /* the RBF leaves' shares vanish at x - x = 0 */
  has = tplvm__kernel_row_reverse(k, p, &row, &adj[k->n_nodes - 1], adj, &ca, &cb, &cw, NULL);
  for (c = 0; c < q; ++c) dx[c] = (has & 2) ? 2.0 * cb * x[c] : 0.0;
}

/* Rows of K(X, X*): row i for x_i (xt q x n, column i) against xst (q x m). */
static void tplvm__kernel_cross_rows(const tplvm_kernel *k, const tplvm__kplan *p, int n, int m,
                                     int q, const double *x, size_t ldx, const double *xst,
                                     double *kmat, size_t ldk, double *scr) {
  int i;
  tplvm__krow row;
  tplvm__krow_init(k, m, scr, &row);
  row.m = m;
  row.diag = -1;
  for (i = 0; i < n; ++i) {
    tplvm__kernel_row(k, p, q, x + (size_t)i * ldx, 1, xst, (size_t)m, &row);
    memcpy(kmat + (size_t)i * ldk, tplvm__krow_root(k, &row), (size_t)m * sizeof(double));
  }
}

static tplvm_result tplvm__check_points(const tplvm_context *ctx, int n, int q, const double *x,
                                        size_t ldx, const char *what) {
  if (!x) return TPLVM__FAIL(ctx, TPLVM_ERR_NULL_ARGUMENT, what);
  if (n < 1 || q < 1) return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_SIZE, what);
  if (ldx < (size_t)q) return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_STRIDE, what);
  if (!tplvm__size_ok((size_t)n, ldx, 1) || !tplvm__size_ok((size_t)n, (size_t)n, 4))
    return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_SIZE, what);
  if (!tplvm__all_finite_2d(x, n, q, ldx)) return TPLVM__FAIL(ctx, TPLVM_ERR_NOT_FINITE, what);
  return TPLVM_OK;
}

TPLVM_DEF tplvm_result tplvm_kernel_matrix(const tplvm_context *ctx, const tplvm_kernel *k, int n,
                                           int q, const tplvm_real *x, size_t ldx, tplvm_real *kmat,
                                           size_t ldk) {
  tplvm__kplan plan;
  double *scr;
  tplvm_result r;
  if ((r = tplvm_kernel_validate(k)) < 0) return TPLVM__FAIL(ctx, r, "kernel: invalid");
  if ((r = tplvm__check_points(ctx, n, q, x, ldx, "kernel_matrix: x")) < 0) return r;
  if (!tplvm__kernel_dims_ok(k, q)) return TPLVM__FAIL(ctx, TPLVM_ERR_KERNEL_DIMS, "kernel: dims");
  if ((r = tplvm__check_rect(ctx, n, n, kmat, ldk, "kernel_matrix: kmat")) < 0) return r;
  scr = (double *)tplvm__alloc(ctx, ((size_t)q + tplvm__kernel_scratch(k)) * n * sizeof(double));
  if (!scr) return TPLVM__FAIL(ctx, TPLVM_ERR_OUT_OF_MEMORY, "kernel: scratch");
  tplvm__kernel_plan(k, &plan);
  tplvm__transpose(n, q, x, ldx, scr, (size_t)n);
  tplvm__kernel_sym(k, &plan, n, q, scr, kmat, ldk, 1, scr + (size_t)q * n);
  tplvm__free(ctx, scr);
  return TPLVM_OK;
}

TPLVM_DEF tplvm_result tplvm_kernel_cross(const tplvm_context *ctx, const tplvm_kernel *k, int n,
                                          int m, int q, const tplvm_real *x, size_t ldx,
                                          const tplvm_real *xs, size_t ldxs, tplvm_real *kmat,
                                          size_t ldk) {
  tplvm__kplan plan;
  double *scr;
  tplvm_result r;
  if ((r = tplvm_kernel_validate(k)) < 0) return TPLVM__FAIL(ctx, r, "kernel: invalid");
  if ((r = tplvm__check_points(ctx, n, q, x, ldx, "kernel_cross: x")) < 0) return r;
  if (!tplvm__kernel_dims_ok(k, q)) return TPLVM__FAIL(ctx, TPLVM_ERR_KERNEL_DIMS, "kernel: dims");
  if ((r = tplvm__check_points(ctx, m, q, xs, ldxs, "kernel_cross: xs")) < 0) return r;
  if ((r = tplvm__check_rect(ctx, n, m, kmat, ldk, "kernel_cross: kmat")) < 0) return r;
  scr = (double *)tplvm__alloc(ctx, ((size_t)q + tplvm__kernel_scratch(k)) * m * sizeof(double));
  if (!scr) return TPLVM__FAIL(ctx, TPLVM_ERR_OUT_OF_MEMORY, "kernel: scratch");
  tplvm__kernel_plan(k, &plan);
  tplvm__transpose(m, q, xs, ldxs, scr, (size_t)m);
  tplvm__kernel_cross_rows(k, &plan, n, m, q, x, ldx, scr, kmat, ldk, scr + (size_t)q * m);
  tplvm__free(ctx, scr);
  return TPLVM_OK;
}

static void tplvm__kernel_diag(const tplvm_kernel *k, const tplvm__kplan *p, int n, int q,
                               const double *x, size_t ldx, int include_white, double *d) {
  double scr[TPLVM_KERNEL_MAX_NODES + 2];
  tplvm__krow row;
  int i;
  row.val = scr;
  row.r2 = scr + k->n_nodes;
  row.dot = row.r2 + 1;
  row.m = 1;
  row.diag = include_white ? 0 : -1;
  for (i = 0; i < n; ++i) {
    const double *xi = x + (size_t)i * ldx;
    tplvm__kernel_row(k, p, q, xi, 1, xi, 1, &row);
    d[i] = *tplvm__krow_root(k, &row);
  }
}

TPLVM_DEF tplvm_result tplvm_kernel_diag(const tplvm_kernel *k, int n, int q, const tplvm_real *x,
                                         size_t ldx, int include_white, tplvm_real *d) {
  tplvm__kplan plan;
  tplvm_result r;
  if ((r = tplvm_kernel_validate(k)) < 0) return r;
  if ((r = tplvm__check_points(NULL, n, q, x, ldx, "kernel_diag: x")) < 0) return r;
  if (!tplvm__kernel_dims_ok(k, q)) return TPLVM_ERR_KERNEL_DIMS;
  if (!d) return TPLVM_ERR_NULL_ARGUMENT;
  tplvm__kernel_plan(k, &plan);
  tplvm__kernel_diag(k, &plan, n, q, x, ldx, include_white, d);
  return TPLVM_OK;
}

TPLVM_DEF tplvm_result tplvm_kernel_gradient(const tplvm_context *ctx, const tplvm_kernel *k, int n,
                                             int q, const tplvm_real *x, size_t ldx,
                                             const tplvm_real *g, size_t ldg, tplvm_real *dx,
                                             size_t lddx, tplvm_real *dtheta) {
  tplvm__kplan plan;
  double *scr, *dxt;
  tplvm_result r;
  if ((r = tplvm_kernel_validate(k)) < 0) return TPLVM__FAIL(ctx, r, "kernel: invalid");
  if ((r = tplvm__check_points(ctx, n, q, x, ldx, "kernel_gradient: x")) < 0) return r;
  if (!tplvm__kernel_dims_ok(k, q)) return TPLVM__FAIL(ctx, TPLVM_ERR_KERNEL_DIMS, "kernel: dims");
  if ((r = tplvm__check_rect(ctx, n, n, g, ldg, "kernel_gradient: g")) < 0) return r;
  if (dx && lddx < (size_t)q) return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_STRIDE, "kernel: lddx");
  if (!tplvm__all_finite_2d(g, n, n, ldg))
    return TPLVM__FAIL(ctx, TPLVM_ERR_NOT_FINITE, "kernel: G not finite");
  scr =
      (double *)tplvm__alloc(ctx, (2u * (size_t)q + tplvm__kernel_scratch(k)) * n * sizeof(double));
  if (!scr) return TPLVM__FAIL(ctx, TPLVM_ERR_OUT_OF_MEMORY, "kernel: scratch");
  tplvm__kernel_plan(k, &plan);
  dxt = scr + (size_t)q * n;
  tplvm__transpose(n, q, x, ldx, scr, (size_t)n);
  tplvm__kernel_grad_sym(k, &plan, n, q, scr, g, ldg, 0, dx ? dxt : NULL, dtheta,
                         dxt + (size_t)q * n);
  if (dx) tplvm__transpose(q, n, dxt, (size_t)n, dx, lddx);
  tplvm__free(ctx, scr);
  return TPLVM_OK;
}

/* ---- in files ---- */

/* A kernel: node count, parameter count, each node (type, children, parameter; -1 as all ones)
   and the log hyperparameters; reading validates the tree. */
static void tplvm__io_kernel(tplvm__io *io, tplvm_kernel *k) {
  int i;
  if (io->reading) tplvm_kernel_init(k);
  tplvm__io_int(io, &k->n_nodes, 1, TPLVM_KERNEL_MAX_NODES);
  tplvm__io_int(io, &k->n_params, 0, TPLVM_KERNEL_MAX_PARAMS);
  for (i = 0; i < k->n_nodes && io->err == TPLVM_OK; ++i) {
    int t = (int)k->node[i].type;
    tplvm__io_int(io, &t, 0, (int)TPLVM_KERNEL_TYPE_COUNT - 1);
    k->node[i].type = (tplvm_kernel_type)t;
    tplvm__io_int(io, &k->node[i].a, -1, TPLVM_KERNEL_MAX_NODES - 1);
    tplvm__io_int(io, &k->node[i].b, -1, TPLVM_KERNEL_MAX_NODES - 1);
    tplvm__io_int(io, &k->node[i].param, -1, TPLVM_KERNEL_MAX_PARAMS - 1);
    if (k->node[i].type == TPLVM_KERNEL_RBF_ARD) /* only this type has it: older files load */
      tplvm__io_int(io, &k->node[i].dims, 1, TPLVM_KERNEL_MAX_PARAMS - 1);
  }
  tplvm__io_f64s(io, k->log_params, (size_t)k->n_params, 1);
  if (io->reading && io->err == TPLVM_OK && tplvm_kernel_validate(k) != TPLVM_OK)
    tplvm__io_bad(io, TPLVM_ERR_CORRUPT);
}

/* ============================================================================================
   >>impl-optim
   L-BFGS two-loop recursion (Nocedal & Wright, Alg. 7.4) with H0 = s^T y / y^T y, and the
   strong-Wolfe line search of Nocedal & Wright Alg. 3.5/3.6 (bracket, then zoom with
   safeguarded cubic interpolation). Non-finite trial values shorten the step.
   ============================================================================================ */

#define TPLVM__LBFGS_MAX_PAST 64

TPLVM_DEF void tplvm_lbfgs_param_init(tplvm_lbfgs_param *p) {
  if (!p) return;
  p->m = 8;
  p->epsilon = 1e-5;
  p->past = 5;
  p->delta = 1e-10;
  p->max_iterations = 1000;
  p->max_linesearch = 40;
  p->min_step = 1e-20;
  p->max_step = 1e20;
  p->ftol = 1e-4;
  p->wolfe = 0.9;
  p->max_evaluations = 0;
}

/* The field a tplvm_lbfgs_param_validate code is about, for the log. */
static const char *tplvm__lbfgs_field(tplvm_result r) {
  switch (r) {
    case TPLVM_ERR_INVALID_M: return "lbfgs param: m";
    case TPLVM_ERR_INVALID_EPSILON: return "lbfgs param: epsilon";
    case TPLVM_ERR_INVALID_PAST: return "lbfgs param: past";
    case TPLVM_ERR_INVALID_DELTA: return "lbfgs param: delta";
    case TPLVM_ERR_INVALID_MAX_ITERATIONS: return "lbfgs param: max_iterations";
    case TPLVM_ERR_INVALID_MAX_LINESEARCH: return "lbfgs param: max_linesearch";
    case TPLVM_ERR_INVALID_MIN_STEP: return "lbfgs param: min_step";
    case TPLVM_ERR_INVALID_MAX_STEP: return "lbfgs param: max_step";
    case TPLVM_ERR_INVALID_FTOL: return "lbfgs param: ftol";
    case TPLVM_ERR_INVALID_WOLFE: return "lbfgs param: wolfe";
    case TPLVM_ERR_INVALID_MAX_EVALUATIONS: return "lbfgs param: max_evaluations";
    default: return "lbfgs param";
  }
}

TPLVM_DEF tplvm_result tplvm_lbfgs_param_validate(const tplvm_lbfgs_param *p) {
  if (!p) return TPLVM_ERR_NULL_ARGUMENT;
  if (p->m < 1 || p->m > 1024) return TPLVM_ERR_INVALID_M;
  if (!(p->epsilon >= 0.0) || p->epsilon > DBL_MAX) return TPLVM_ERR_INVALID_EPSILON;
  if (p->past < 0 || p->past > TPLVM__LBFGS_MAX_PAST) return TPLVM_ERR_INVALID_PAST;
  if (!(p->delta >= 0.0) || p->delta > DBL_MAX) return TPLVM_ERR_INVALID_DELTA;
  if (p->max_iterations < 0) return TPLVM_ERR_INVALID_MAX_ITERATIONS;
  if (p->max_linesearch < 1) return TPLVM_ERR_INVALID_MAX_LINESEARCH;
  if (!(p->min_step > 0.0) || p->min_step > DBL_MAX) return TPLVM_ERR_INVALID_MIN_STEP;
  if (!(p->max_step > p->min_step) || p->max_step > DBL_MAX) return TPLVM_ERR_INVALID_MAX_STEP;
  if (!(p->ftol > 0.0 && p->ftol < 0.5)) return TPLVM_ERR_INVALID_FTOL;
  if (!(p->wolfe > p->ftol && p->wolfe < 1.0)) return TPLVM_ERR_INVALID_WOLFE;
  if (p->max_evaluations < 0) return TPLVM_ERR_INVALID_MAX_EVALUATIONS;
  return TPLVM_OK;
}

TPLVM_DEF size_t tplvm_lbfgs_workspace_size(int n, int m) {
  if (n < 1 || m < 1 || !tplvm__size_ok((size_t)n, 2u * (size_t)m + 5u, 1)) return 0;
  return ((size_t)n * (2u * (size_t)m + 4u) + 2u * (size_t)m) * sizeof(double) + 64u;
}

typedef struct tplvm__ls {
  tplvm_evaluate_fn evaluate;
  void *user;
  int n, evaluations, max_evaluations;
  const double *x, *d; /* start and direction */
  double *xt, *gt;     /* trial point and its gradient */
  double f0, dg0, c1, c2;
} tplvm__ls;

/* phi(a) = f(x + a d); returns its value, phi'(a) in *dphi. */
static double tplvm__ls_eval(tplvm__ls *ls, double a, double *dphi) {
  int i;
  double f;
  for (i = 0; i < ls->n; ++i) ls->xt[i] = ls->x[i] + a * ls->d[i];
  f = ls->evaluate(ls->user, ls->xt, ls->gt, ls->n);
  ls->evaluations++;
  *dphi = tplvm__dot(ls->n, ls->gt, ls->d);
  if (f != f || f > DBL_MAX || f < -DBL_MAX || *dphi != *dphi || fabs(*dphi) > DBL_MAX)
    return HUGE_VAL;
  return f;
}

/* Minimiser of the cubic through (a, fa, da) and (b, fb, db), kept inside the middle 80% of
   the interval; bisection when the cubic has no usable minimiser. */
static double tplvm__cubic_step(double a, double fa, double da, double b, double fb, double db) {
  double lo = a < b ? a : b, hi = a < b ? b : a, w = hi - lo, t;
  double d1 = da + db - 3.0 * (fa - fb) / (a - b);
  double disc = d1 * d1 - da * db;
  if (fa > DBL_MAX || fb > DBL_MAX || !(disc >= 0.0)) return 0.5 * (a + b);
  {
    double d2 = (b > a ? 1.0 : -1.0) * sqrt(disc);
    double den = db - da + 2.0 * d2;
    if (den == 0.0) return 0.5 * (a + b);
    t = b - (b - a) * (db + d2 - d1) / den;
  }
  if (!(t >= lo + 0.1 * w && t <= hi - 0.1 * w)) t = 0.5 * (a + b);
  return t;
}

/* Strong-Wolfe line search. On success returns 1 with the accepted step in *step and the trial
   point/gradient/value in ls->xt, ls->gt, *fout. Returns 0 when no acceptable step was found;
   *step then holds the best sufficient-decrease step seen (0 if none). */
static int tplvm__line_search(tplvm__ls *ls, double a, double max_step, double *step,
                              double *fout) {
  double a_prev = 0.0, f_prev = ls->f0, d_prev = ls->dg0;
  double lo, hi, f_lo, d_lo, f_hi, d_hi, f, dphi;
  int first = 1;
  double armijo_best = 0.0, f_armijo = ls->f0;
  for (;;) {
    if (ls->evaluations >= ls->max_evaluations) goto fail;
    f = tplvm__ls_eval(ls, a, &dphi);
    if (f > DBL_MAX) { /* unusable point: shorten towards the last good step */
      max_step = a;
      a = a_prev + 0.5 * (a - a_prev);
      if (a - a_prev <= 1e-16 * (a_prev > 1.0 ? a_prev : 1.0)) goto fail;
      continue;
    }
    if (f <= ls->f0 + ls->c1 * a * ls->dg0 && f < f_armijo) {
      armijo_best = a;
      f_armijo = f;
    }
    if (f > ls->f0 + ls->c1 * a * ls->dg0 || (!first && f >= f_prev)) {
      lo = a_prev;
      f_lo = f_prev;
      d_lo = d_prev;
      hi = a;
      f_hi = f;
      d_hi = dphi;
      break;
    }
    if (fabs(dphi) <= -ls->c2 * ls->dg0) {
      *step = a;
      *fout = f;
      return 1;
    }
    if (dphi >= 0.0) {
      lo = a;
      f_lo = f;
      d_lo = dphi;
      hi = a_prev;
      f_hi = f_prev;
      d_hi = d_prev;
      break;
    }
    first = 0;
    a_prev = a;
    f_prev = f;
    d_prev = dphi;
    if (a >= max_step) goto fail;
    a = 4.0 * a < max_step ? 4.0 * a : max_step;
  }
  /* zoom: lo satisfies sufficient decrease with the lowest value seen, hi brackets */
  for (;;) {
    double t;
    if (ls->evaluations >= ls->max_evaluations) goto fail;
    if (fabs(hi - lo) <= 1e-16 * (lo > 1.0 ? lo : 1.0)) goto fail;
    t = tplvm__cubic_step(lo, f_lo, d_lo, hi, f_hi, d_hi);
    f = tplvm__ls_eval(ls, t, &dphi);
    if (f <= ls->f0 + ls->c1 * t * ls->dg0 && f < f_armijo) {
      armijo_best = t;
      f_armijo = f;
    }
    if (f > ls->f0 + ls->c1 * t * ls->dg0 || f >= f_lo) {
      hi = t;
      f_hi = f;
      d_hi = dphi;
    } else {
      if (fabs(dphi) <= -ls->c2 * ls->dg0) {
        *step = t;
        *fout = f;
        return 1;
      }
      if (dphi * (hi - lo) >= 0.0) {
        hi = lo;
        f_hi = f_lo;
        d_hi = d_lo;
      }
      lo = t;
      f_lo = f;
      d_lo = dphi;
    }
  }
fail:
  *step = armijo_best;
  *fout = f_armijo;
  return 0;
}

TPLVM_DEF tplvm_result tplvm_lbfgs(const tplvm_context *ctx, int n, tplvm_real *x, tplvm_real *fx,
                                   tplvm_evaluate_fn evaluate, tplvm_progress_fn progress,
                                   void *user, const tplvm_lbfgs_param *param, void *work,
                                   tplvm_lbfgs_info *report) {
  tplvm_lbfgs_param p;
  void *owned = NULL;
  double *g, *d, *xt, *gt, *s, *y, *rho, *alf;
  double f, pf[TPLVM__LBFGS_MAX_PAST], xnorm, gnorm, step = 0.0;
  int k = 0, i, j, m, head = 0, filled = 0;
  tplvm_result status;
  tplvm__ls ls;
  size_t bytes;
  if (!x || !evaluate) return TPLVM__FAIL(ctx, TPLVM_ERR_NULL_ARGUMENT, "lbfgs: x or evaluate");
  if (n < 1) return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_SIZE, "lbfgs: n < 1");
  if (param)
    p = *param;
  else
    tplvm_lbfgs_param_init(&p);
  if ((status = tplvm_lbfgs_param_validate(&p)) < 0)
    return TPLVM__FAIL(ctx, status, tplvm__lbfgs_field(status));
  m = p.m;
  bytes = tplvm_lbfgs_workspace_size(n, m);
  if (!bytes) return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_SIZE, "lbfgs: n too large");
  if (!tplvm__all_finite(x, (size_t)n))
    return TPLVM__FAIL(ctx, TPLVM_ERR_NOT_FINITE, "lbfgs: x0 not finite");
  if (!work) {
    owned = tplvm__alloc(ctx, bytes);
    if (!owned) return TPLVM__FAIL(ctx, TPLVM_ERR_OUT_OF_MEMORY, "lbfgs: workspace");
    work = owned;
  }
  g = tplvm__align64(work);
  d = g + n;
  xt = d + n;
  gt = xt + n;
  s = gt + n;
  y = s + (size_t)m * n;
  rho = y + (size_t)m * n;
  alf = rho + m;

  f = evaluate(user, x, g, n);
  ls.evaluations = 1;
  if (f != f || fabs(f) > DBL_MAX || !tplvm__all_finite(g, (size_t)n)) {
    tplvm__free(ctx, owned);
    if (report) {
      report->status = TPLVM_ERR_OBJECTIVE_NOT_FINITE;
      report->iterations = 0;
      report->evaluations = 1;
      report->fx = f;
      report->gnorm = 0.0;
    }
    return TPLVM__FAIL(ctx, TPLVM_ERR_OBJECTIVE_NOT_FINITE, "lbfgs: f(x0) not finite");
  }
  xnorm = sqrt(tplvm__dot(n, x, x));
  gnorm = sqrt(tplvm__dot(n, g, g));
  if (gnorm <= p.epsilon * (xnorm > 1.0 ? xnorm : 1.0)) {
    status = TPLVM_ALREADY_MINIMIZED;
    goto done;
  }
  for (i = 0; i < n; ++i) d[i] = -g[i];
  step = 1.0 / gnorm; /* first step has length 1 */
  ls.evaluate = evaluate;
  ls.user = user;
  ls.n = n;
  ls.xt = xt;
  ls.gt = gt;
  ls.c1 = p.ftol;
  ls.c2 = p.wolfe;
  for (;;) {
    double fnew, ys, yy, dg = tplvm__dot(n, g, d);
    int ok;
    if (!(dg < 0.0)) { /* not a descent direction (lost curvature): restart from -g */
      for (i = 0; i < n; ++i) d[i] = -g[i];
      dg = -gnorm * gnorm;
      filled = 0;
      step = 1.0 / gnorm;
    }
    ls.x = x;
    ls.d = d;
    ls.f0 = f;
    ls.dg0 = dg;
    ls.max_evaluations = ls.evaluations + p.max_linesearch;
    if (p.max_evaluations > 0 && p.max_evaluations < ls.max_evaluations)
      ls.max_evaluations = p.max_evaluations;
    if (step < p.min_step) step = p.min_step;
    if (step > p.max_step) step = p.max_step;
    ok = tplvm__line_search(&ls, step, p.max_step, &step, &fnew);
    if (!ok && ls.evaluations >= p.max_evaluations && p.max_evaluations > 0) {
      status = TPLVM_STOP_MAX_EVALUATIONS; /* the budget ran out inside the search: x is the best */
      goto done;
    }
    if (!ok) { /* take the best sufficient-decrease point, if any, else x stays the best */
      double dphi;
      if (step <= 0.0) {
        status = TPLVM_STOP_LINESEARCH;
        goto done;
      }
      fnew = tplvm__ls_eval(&ls, step, &dphi); /* again, for its gradient */
      if (fnew > DBL_MAX || !(fnew < f)) {
        status = TPLVM_STOP_LINESEARCH;
        goto done;
      }
    }
    /* s = step d, y = gt - g, then move */
    {
      double *sk = s + (size_t)head * n, *yk = y + (size_t)head * n;
      for (i = 0; i < n; ++i) {
        sk[i] = xt[i] - x[i];
        yk[i] = gt[i] - g[i];
        x[i] = xt[i];
        g[i] = gt[i];
      }
      ys = tplvm__dot(n, sk, yk);
      yy = tplvm__dot(n, yk, yk);
      if (ys > DBL_EPSILON * yy && yy > 0.0) { /* keep the pair only with positive curvature */
        rho[head] = 1.0 / ys;
        head = (head + 1) % m;
        if (filled < m) filled++;
      }
    }
    if (p.past > 0) pf[k % p.past] = f;
    f = fnew;
    k++;
    xnorm = sqrt(tplvm__dot(n, x, x));
    gnorm = sqrt(tplvm__dot(n, g, g));
    if (progress) {
      tplvm_lbfgs_progress pr;
      pr.x = x;
      pr.g = g;
      pr.n = n;
      pr.iteration = k;
      pr.evaluations = ls.evaluations;
      pr.fx = f;
      pr.xnorm = xnorm;
      pr.gnorm = gnorm;
      pr.step = step;
      if (progress(user, &pr)) {
        status = TPLVM_CANCELLED;
        goto done;
      }
    }
    if (gnorm <= p.epsilon * (xnorm > 1.0 ? xnorm : 1.0)) {
      status = TPLVM_STOP_GRADIENT;
      goto done;
    }
    if (p.past > 0 && k >= p.past) {
      double old = pf[k % p.past];
      if (old - f <= p.delta * (fabs(f) > 1.0 ? fabs(f) : 1.0)) {
        status = TPLVM_STOP_DECREASE;
        goto done;
      }
    }
    if (p.max_iterations > 0 && k >= p.max_iterations) {
      status = TPLVM_STOP_MAX_ITERATIONS;
      goto done;
    }
    if (p.max_evaluations > 0 && ls.evaluations >= p.max_evaluations) {
      status = TPLVM_STOP_MAX_EVALUATIONS;
      goto done;
    }
    /* two-loop recursion: d = -H g */
    for (i = 0; i < n; ++i) d[i] = -g[i];
    for (j = 0; j < filled; ++j) {
      int idx = (head - 1 - j + 2 * m) % m;
      alf[idx] = rho[idx] * tplvm__dot(n, s + (size_t)idx * n, d);
      {
        const double *yi = y + (size_t)idx * n;
        for (i = 0; i < n; ++i) d[i] -= alf[idx] * yi[i];
      }
    }
    if (filled > 0) {
      int last = (head - 1 + m) % m;
      const double *yl = y + (size_t)last * n;
      double gamma = 1.0 / (rho[last] * tplvm__dot(n, yl, yl));
      for (i = 0; i < n; ++i) d[i] *= gamma;
    }
    for (j = filled - 1; j >= 0; --j) {
      int idx = (head - 1 - j + 2 * m) % m;
      double beta = rho[idx] * tplvm__dot(n, y + (size_t)idx * n, d);
      const double *si = s + (size_t)idx * n;
      for (i = 0; i < n; ++i) d[i] += (alf[idx] - beta) * si[i];
    }
    step = filled > 0 ? 1.0 : 1.0 / gnorm;
  }
done:
  if (fx) *fx = f;
  if (report) {
    report->status = status;
    report->iterations = k;
    report->evaluations = ls.evaluations;
    report->fx = f;
    report->gnorm = gnorm;
  }
  tplvm__free(ctx, owned);
  return status;
}

TPLVM_DEF tplvm_result tplvm_check_gradient(const tplvm_context *ctx, tplvm_evaluate_fn evaluate,
                                            void *user, int n, tplvm_real *x, tplvm_real step,
                                            tplvm_real floor, tplvm_gradient_info *out) {
  double *g, *tmp, gmax = 0.0, emax = 0.0, rmax = 0.0;
  int i, worst = 0;
  if (!evaluate || !x || !out) return TPLVM__FAIL(ctx, TPLVM_ERR_NULL_ARGUMENT, "check_gradient");
  if (n < 1 || !tplvm__size_ok((size_t)n, 2, 1))
    return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_SIZE, "check_gradient: n");
  if (step == 0.0) step = 1e-4;
  if (!(step > 0.0) || step > DBL_MAX)
    return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_STEP, "check_gradient: step");
  if (!(floor >= 0.0) || floor > DBL_MAX)
    return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_FLOOR, "gradient check: floor");
  if (!tplvm__all_finite(x, (size_t)n))
    return TPLVM__FAIL(ctx, TPLVM_ERR_NOT_FINITE, "check_gradient: x not finite");
  g = (double *)tplvm__alloc(ctx, 2u * (size_t)n * sizeof(double));
  if (!g) return TPLVM__FAIL(ctx, TPLVM_ERR_OUT_OF_MEMORY, "check_gradient: scratch");
  tmp = g + n;
  {
    double f0 = evaluate(user, x, g, n);
    if (f0 != f0 || fabs(f0) > DBL_MAX || !tplvm__all_finite(g, (size_t)n)) {
      tplvm__free(ctx, g);
      return TPLVM__FAIL(ctx, TPLVM_ERR_OBJECTIVE_NOT_FINITE, "check_gradient");
    }
  }
  for (i = 0; i < n; ++i) gmax = fabs(g[i]) > gmax ? fabs(g[i]) : gmax;
  for (i = 0; i < n; ++i) {
    double xi = x[i], h = step * (fabs(xi) > 1.0 ? fabs(xi) : 1.0), fp1, fm1, fp2, fm2, fd, e, r,
           den;
    x[i] = xi + h;
    fp1 = evaluate(user, x, tmp, n);
    x[i] = xi - h;
    fm1 = evaluate(user, x, tmp, n);
    x[i] = xi + 2.0 * h;
    fp2 = evaluate(user, x, tmp, n);
    x[i] = xi - 2.0 * h;
    fm2 = evaluate(user, x, tmp, n);
    x[i] = xi;
    fd = (8.0 * (fp1 - fm1) - (fp2 - fm2)) / (12.0 * h);
    e = fabs(fd - g[i]);
    if (e != e) e = HUGE_VAL;
    den = fabs(g[i]) > fabs(fd) ? fabs(g[i]) : fabs(fd);
    if (den < floor) den = floor;
    r = den > 0.0 ? e / den : (e > 0.0 ? HUGE_VAL : 0.0);
    if (e > emax) emax = e;
    if (r > rmax || r != r) {
      rmax = r;
      worst = i;
    }
  }
  out->max_error = gmax > 0.0 ? emax / gmax : emax;
  out->max_rel_error = rmax;
  out->worst_index = worst;
  tplvm__free(ctx, g);
  return TPLVM_OK;
}

/* ============================================================================================
   >>impl-priors
   ============================================================================================ */

static tplvm_result tplvm__cov_validate(int n, const tplvm_lle_cov *c, int *node) {
  int used[TPLVM_COV_MAX_NODES], i, j;
  *node = -1; /* the node at fault, for the message */
  if (!c) return TPLVM_ERR_NULL_ARGUMENT;
  if (c->n_nodes < 1 || c->n_nodes > TPLVM_COV_MAX_NODES) return TPLVM_ERR_INVALID_COVARIANCE;
  memset(used, 0, sizeof used);
  for (i = 0; i < c->n_nodes; ++i) {
    const tplvm_cov_node *nd = &c->node[i];
    *node = i;
    switch (nd->type) {
      case TPLVM_COV_EUCLIDEAN:
        if (!nd->f || nd->dim < 1 || nd->ldf < (size_t)nd->dim) return TPLVM_ERR_INVALID_COVARIANCE;
        for (j = 0; j < n; ++j)
          if (!tplvm__all_finite(nd->f + (size_t)j * nd->ldf, (size_t)nd->dim))
            return TPLVM_ERR_NOT_FINITE;
        break;
      case TPLVM_COV_TRANSITION:
      case TPLVM_COV_TRANSITION_CENTRED:
        if (!nd->t || !nd->set || !(nd->beta > 0.0) || nd->beta > DBL_MAX)
          return TPLVM_ERR_INVALID_COVARIANCE;
        if (!tplvm__all_finite(nd->t, (size_t)n)) return TPLVM_ERR_NOT_FINITE;
        break;
      case TPLVM_COV_SUM:
      case TPLVM_COV_PRODUCT:
        if (nd->a < 0 || nd->b < 0 || nd->a >= i || nd->b >= i || nd->a == nd->b)
          return TPLVM_ERR_INVALID_COVARIANCE;
        used[nd->a]++;
        used[nd->b]++;
        break;
      default: return TPLVM_ERR_INVALID_COVARIANCE;
    }
  }
  for (i = 0; i < c->n_nodes - 1; ++i)
    if (used[i] != 1) return *node = i, TPLVM_ERR_INVALID_COVARIANCE;
  *node = c->n_nodes - 1;
  return used[c->n_nodes - 1] ? TPLVM_ERR_INVALID_COVARIANCE : TPLVM_OK;
}

/* Solve the k x k system a x = b in place (b becomes x) by Gaussian elimination with partial
   pivoting: local covariances with a transition term need not be positive definite. Returns
   1 when a pivot falls below tiny. */
static int tplvm__solve_small(int k, double *a, double *b, double tiny) {
  int i, j, r, piv;
  for (i = 0; i < k; ++i) {
    double best = fabs(a[(size_t)i * k + i]), t;
    piv = i;
    for (r = i + 1; r < k; ++r)
      if (fabs(a[(size_t)r * k + i]) > best) {
        best = fabs(a[(size_t)r * k + i]);
        piv = r;
      }
    if (!(best > tiny)) return 1;
    if (piv != i) {
      for (j = 0; j < k; ++j) {
        t = a[(size_t)i * k + j];
        a[(size_t)i * k + j] = a[(size_t)piv * k + j];
        a[(size_t)piv * k + j] = t;
      }
      t = b[i];
      b[i] = b[piv];
      b[piv] = t;
    }
    for (r = i + 1; r < k; ++r) {
      double f = a[(size_t)r * k + i] / a[(size_t)i * k + i];
      for (j = i; j < k; ++j) a[(size_t)r * k + j] -= f * a[(size_t)i * k + j];
      b[r] -= f * b[i];
    }
  }
  for (i = k - 1; i >= 0; --i) {
    double sacc = b[i];
    for (j = i + 1; j < k; ++j) sacc -= a[(size_t)i * k + j] * b[j];
    b[i] = sacc / a[(size_t)i * k + i];
  }
  return 0;
}

/* Transition similarity of frames a and b: exp(-beta (t_a - t_b)^2) when both are in the
   same transition set, else 0 (so 1 for a member with itself, 0 for a non-member). */
static double tplvm__trans_kappa(const tplvm_cov_node *nd, int a, int b) {
  double dt;
  if (nd->set[a] < 0 || nd->set[a] != nd->set[b]) return 0.0;
  dt = nd->t[a] - nd->t[b];
  return exp(-nd->beta * dt * dt);
}

/* C_jl(i) of the covariance tree (val: node scratch). */
static double tplvm__cov_eval(const tplvm_lle_cov *c, int i, int j, int l, double *val) {
  int t, e;
  for (t = 0; t < c->n_nodes; ++t) {
    const tplvm_cov_node *nd = &c->node[t];
    switch (nd->type) {
      case TPLVM_COV_EUCLIDEAN: { /* Eqs. 4, 7, 8 */
        const double *fi = nd->f + (size_t)i * nd->ldf, *fj = nd->f + (size_t)j * nd->ldf,
                     *fl = nd->f + (size_t)l * nd->ldf;
        double sacc = 0.0;
        for (e = 0; e < nd->dim; ++e) sacc += (fi[e] - fj[e]) * (fi[e] - fl[e]);
        val[t] = sacc;
      } break;
      case TPLVM_COV_TRANSITION: { /* Eq. 6 */
        double dt = nd->t[j] - nd->t[l];
        int same = nd->set[j] >= 0 && nd->set[j] == nd->set[l];
        val[t] = 1.0 - (same ? exp(-nd->beta * dt * dt) : 0.0);
      } break;
      case TPLVM_COV_TRANSITION_CENTRED: { /* Eq. 6 as a distance, centred at i like Eq. 4 */
        val[t] = tplvm__trans_kappa(nd, i, i) - tplvm__trans_kappa(nd, i, j) -
                 tplvm__trans_kappa(nd, i, l) + tplvm__trans_kappa(nd, j, l);
      } break;
      case TPLVM_COV_SUM: val[t] = val[nd->a] + val[nd->b]; break;
      case TPLVM_COV_PRODUCT: val[t] = val[nd->a] * val[nd->b]; break;
      default: val[t] = 0.0; break;
    }
  }
  return val[c->n_nodes - 1];
}

TPLVM_DEF tplvm_result tplvm_lle_weights(const tplvm_context *ctx, int n, const tplvm_lle_cov *cov,
                                         int k, tplvm_real reg, int *nbr, tplvm_real *w) {
  double val[TPLVM_COV_MAX_NODES], *scr, *dist, *cm, *wi;
  int i, j, a, b, node;
  tplvm_result r;
  if (!cov || !nbr || !w)
    return TPLVM__FAIL(ctx, TPLVM_ERR_NULL_ARGUMENT, "lle_weights: cov, nbr or w NULL");
  if (n < 2) return TPLVM__FAIL(ctx, TPLVM_ERR_TOO_FEW_POINTS, "lle: n < 2");
  if (k < 1 || k >= n)
    return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_NEIGHBOURS, "lle: need 1 <= K < N");
  if (reg < 0.0) reg = 1e-3;
  if (!(reg <= DBL_MAX)) return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_REGULARISER, "lle: regulariser");
  if ((r = tplvm__cov_validate(n, cov, &node)) < 0)
    return TPLVM__FAILI(ctx, r, "lle_weights: covariance node", node);
  if (!tplvm__size_ok((size_t)n, (size_t)k, 2) || !tplvm__size_ok((size_t)k, (size_t)k, 2))
    return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_SIZE, "lle_weights: n x k too large");
  /* scratch: distances n, C k x k, weights k, candidate order n (ints), results n k x 2 */
  scr =
      (double *)tplvm__alloc(ctx, ((size_t)n + (size_t)k * k + k + (size_t)n * k) * sizeof(double) +
                                      ((size_t)n + (size_t)n * k) * sizeof(int));
  if (!scr) return TPLVM__FAIL(ctx, TPLVM_ERR_OUT_OF_MEMORY, "lle: scratch");
  dist = scr;
  cm = dist + n;
  wi = cm + (size_t)k * k;
  {
    double *wout = wi + k;
    int *order = (int *)(void *)(wout + (size_t)n * k), *nout = order + n;
    for (i = 0; i < n; ++i) {
      double tr = 0.0, tot = 0.0;
      int cnt = 0;
      for (j = 0; j < n; ++j) /* neighbours: the k smallest C_jj(i), ties by index */
        if (j != i) {
          double dj = tplvm__cov_eval(cov, i, j, j, val);
          int pos = cnt < k ? cnt : k;
          if (cnt >= k && !(dj < dist[k - 1])) continue;
          while (pos > 0 && dj < dist[pos - 1]) {
            if (pos < k) {
              dist[pos] = dist[pos - 1];
              order[pos] = order[pos - 1];
            }
            --pos;
          }
          dist[pos] = dj;
          order[pos] = j;
          if (cnt < k) ++cnt;
        }
      for (a = 0; a < k; ++a) /* the local covariance of Eq. 4 */
        for (b = 0; b <= a; ++b)
          cm[(size_t)a * k + b] = cm[(size_t)b * k + a] =
              tplvm__cov_eval(cov, i, order[a], order[b], val);
      for (a = 0; a < k; ++a) tr += cm[(size_t)a * k + a];
      if (!(tr > 0.0)) /* not a Gram matrix (a transition term alone): scale by its entries */
        for (a = 0; a < k * k; ++a) tr = fabs(cm[a]) * k > tr ? fabs(cm[a]) * k : tr;
      if (!(tr > 0.0) || tr > DBL_MAX) {
        tplvm__free(ctx, scr);
        return TPLVM__FAIL(ctx, TPLVM_ERR_DUPLICATE_POINTS, "lle: zero local covariance");
      }
      for (a = 0; a < k; ++a) cm[(size_t)a * k + a] += reg * tr / k + 1e-14 * tr;
      for (a = 0; a < k; ++a) wi[a] = 1.0; /* C w = 1, then rescale to sum to one */
      if (tplvm__solve_small(k, cm, wi, 1e-13 * tr)) {
        tplvm__free(ctx, scr);
        return TPLVM__FAIL(ctx, TPLVM_ERR_DUPLICATE_POINTS, "lle: singular local covariance");
      }
      for (a = 0; a < k; ++a) tot += wi[a];
      if (!(fabs(tot) > 1e-300)) {
        tplvm__free(ctx, scr);
        return TPLVM__FAIL(ctx, TPLVM_ERR_DUPLICATE_POINTS, "lle: weights do not normalise");
      }
      for (a = 0; a < k; ++a) {
        wout[(size_t)i * k + a] = wi[a] / tot;
        nout[(size_t)i * k + a] = order[a];
      }
    }
    memcpy(w, wout, (size_t)n * k * sizeof(double));
    memcpy(nbr, nout, (size_t)n * k * sizeof(int));
  }
  tplvm__free(ctx, scr);
  return TPLVM_OK;
}

/* ---- phase (Sec. 4.1) ---- */

static double tplvm__wrap_2pi(double a) {
  const double tp = 6.283185307179586477;
  a = fmod(a, tp);
  return a < 0.0 ? a + tp : a;
}

/* Mean of t values at stride ld (the channel means are recomputed, not stored: the phase
   estimate allocates nothing and so needs no context). */
static double tplvm__column_mean(int t, const double *y, size_t ld) {
  double sacc = 0.0;
  int k;
  for (k = 0; k < t; ++k) sacc += y[(size_t)k * ld];
  return sacc / t;
}

/* Power at frequency f (cycles per frame) summed over channels (each less its mean); the
   complex coefficient of the strongest channel in (re, im) and its index in *best when best
   is not NULL. */
static double tplvm__fourier_power(int t, int d, const double *y, size_t ldy, double f, double *re,
                                   double *im, int *best) {
  double tot = 0.0, top = -1.0;
  int c, k;
  for (c = 0; c < d; ++c) {
    double a = 0.0, b = 0.0, pw, mu = tplvm__column_mean(t, y + c, ldy);
    for (k = 0; k < t; ++k) {
      double v = y[(size_t)k * ldy + c] - mu, w = 6.283185307179586477 * f * k;
      a += v * cos(w);
      b -= v * sin(w);
    }
    pw = a * a + b * b;
    tot += pw;
    if (best && pw > top) {
      top = pw;
      *best = c;
      *re = a;
      *im = b;
    }
  }
  return tot;
}

TPLVM_DEF tplvm_result tplvm_phase_fourier(int t, int d, const tplvm_real *y, size_t ldy,
                                           tplvm_real *phase, tplvm_real *period) {
  double fbest = 0.0, pbest = -1.0, fl, fh, df, re = 0.0, im = 0.0, var = 0.0, phi0;
  int c, k, steps, i, best = 0;
  if (!y || !phase) return TPLVM_ERR_NULL_ARGUMENT;
  if (t < 4 || d < 1) return TPLVM_ERR_INVALID_SIZE;
  if (ldy < (size_t)d) return TPLVM_ERR_INVALID_STRIDE;
  if (!tplvm__all_finite_2d(y, t, d, ldy)) return TPLVM_ERR_NOT_FINITE;
  for (c = 0; c < d; ++c) {
    double mu = tplvm__column_mean(t, y + c, ldy);
    for (k = 0; k < t; ++k) var += (y[(size_t)k * ldy + c] - mu) * (y[(size_t)k * ldy + c] - mu);
  }
  if (!(var > 1e-300)) return TPLVM_ERR_NOT_PERIODIC;
  fl = 1.5 / t; /* at least one and a half cycles, at most one per two frames */
  fh = 0.5;
  df = 0.25 / t;
  steps = (int)((fh - fl) / df) + 1;
  for (i = 0; i < steps; ++i) {
    double f = fl + i * df, pw = tplvm__fourier_power(t, d, y, ldy, f, NULL, NULL, NULL);
    if (pw > pbest) {
      pbest = pw;
      fbest = f;
    }
  }
  { /* parabola through the peak and its neighbours */
    double pm = tplvm__fourier_power(t, d, y, ldy, fbest - df, NULL, NULL, NULL);
    double pp = tplvm__fourier_power(t, d, y, ldy, fbest + df, NULL, NULL, NULL);
    double den = pm - 2.0 * pbest + pp;
    if (den < 0.0) {
      double off = 0.5 * (pm - pp) / den;
      if (off > -1.0 && off < 1.0) fbest += off * df;
    }
  }
  tplvm__fourier_power(t, d, y, ldy, fbest, &re, &im, &best);
  /* y_best ~ A cos(2 pi f t + arg(re + i im)): phase zero at the channel's peak */
  phi0 = atan2(im, re);
  for (k = 0; k < t; ++k) phase[k] = tplvm__wrap_2pi(6.283185307179586477 * fbest * k + phi0);
  if (period) *period = 1.0 / fbest;
  return TPLVM_OK;
}

TPLVM_DEF tplvm_result tplvm_phase_keyframes(int t, int n_keys, const int *keys, tplvm_real phase0,
                                             tplvm_real *phase) {
  int k, j;
  if (!keys || !phase) return TPLVM_ERR_NULL_ARGUMENT;
  if (t < 1) return TPLVM_ERR_INVALID_SIZE;
  if (!(fabs(phase0) <= DBL_MAX)) return TPLVM_ERR_NOT_FINITE;
  if (n_keys < 2) return TPLVM_ERR_INVALID_KEYFRAMES;
  for (j = 0; j < n_keys; ++j)
    if (keys[j] < 0 || keys[j] >= t || (j > 0 && keys[j] <= keys[j - 1]))
      return TPLVM_ERR_INVALID_KEYFRAMES;
  for (k = 0, j = 0; k < t; ++k) {
    double a;
    while (j + 2 < n_keys && k >= keys[j + 1]) ++j; /* the interval [keys[j], keys[j+1]] */
    a = (double)(k - keys[j]) / (keys[j + 1] - keys[j]);
    phase[k] = tplvm__wrap_2pi(phase0 + 6.283185307179586477 * (j + a));
  }
  return TPLVM_OK;
}

TPLVM_DEF tplvm_result tplvm_detect_contacts(int t, const tplvm_real *height, size_t stride,
                                             tplvm_real level, int half_window, int *contact,
                                             int *count) {
  double lo = HUGE_VAL, hi = -HUGE_VAL, cut;
  int k, j, n = 0;
  if (!height || !contact) return TPLVM_ERR_NULL_ARGUMENT;
  if (t < 1 || stride < 1) return TPLVM_ERR_INVALID_SIZE;
  if (!(level > 0.0 && level <= 1.0) || half_window < 1) return TPLVM_ERR_INVALID_CONTACT_PARAM;
  for (k = 0; k < t; ++k) {
    double v = height[(size_t)k * stride];
    if (!(fabs(v) <= DBL_MAX)) return TPLVM_ERR_NOT_FINITE;
    lo = v < lo ? v : lo;
    hi = v > hi ? v : hi;
  }
  cut = lo + level * (hi - lo);
  for (k = 0, j = -half_window - 1; k < t; ++k) { /* j: the last strike */
    double v = height[(size_t)k * stride];
    int strike = hi > lo && v <= cut && (k == 0 || height[(size_t)(k - 1) * stride] > cut) &&
                 k - j > half_window;
    contact[k] = strike;
    if (strike) j = k;
    n += strike;
  }
  if (count) *count = n;
  return TPLVM_OK;
}

/* ---- transition kernels for back-constraints (Eq. 9; the gate beyond it) ---- */

TPLVM_DEF tplvm_result tplvm_transition_similarity(int n, const tplvm_real *t, int n_trans,
                                                   const tplvm_real *s, const int *set,
                                                   tplvm_real gamma, tplvm_real *kmat, size_t ldk) {
  int i, j, m, ns = 0;
  if (!t || !s || !set || !kmat) return TPLVM_ERR_NULL_ARGUMENT;
  if (n < 1 || n_trans < 1) return TPLVM_ERR_INVALID_SIZE;
  if (ldk < (size_t)n) return TPLVM_ERR_INVALID_STRIDE;
  if (!(gamma > 0.0) || gamma > DBL_MAX) return TPLVM_ERR_INVALID_HYPERPARAMETER;
  if (!tplvm__all_finite(t, (size_t)n) || !tplvm__all_finite(s, (size_t)n_trans))
    return TPLVM_ERR_NOT_FINITE;
  for (m = 0; m < n_trans; ++m) {
    if (set[m] < 0 || set[m] >= n_trans) return TPLVM_ERR_INVALID_TRANSITION_SET;
    if (set[m] + 1 > ns) ns = set[m] + 1;
  }
  /* K = Phi Phi^T with Phi_is = sum over the set's frames of k(t_i, s_m) (Eq. 9 regrouped) */
  for (i = 0; i < n; ++i)
    for (j = 0; j <= i; ++j) {
      double sacc = 0.0;
      int st;
      for (st = 0; st < ns; ++st) {
        double pi = 0.0, pj = 0.0;
        for (m = 0; m < n_trans; ++m)
          if (set[m] == st) {
            double di = t[i] - s[m], dj = t[j] - s[m];
            pi += exp(-0.5 * gamma * di * di);
            pj += exp(-0.5 * gamma * dj * dj);
          }
        sacc += pi * pj;
      }
      kmat[(size_t)i * ldk + j] = kmat[(size_t)j * ldk + i] = sacc;
    }
  return TPLVM_OK;
}

TPLVM_DEF tplvm_result tplvm_transition_gate(int n, const tplvm_real *t, int n_trans,
                                             const tplvm_real *s, tplvm_real gamma, tplvm_real *g,
                                             size_t ldg) {
  int i, j, m;
  if (!t || !s || !g) return TPLVM_ERR_NULL_ARGUMENT;
  if (n < 1 || n_trans < 1) return TPLVM_ERR_INVALID_SIZE;
  if (ldg < (size_t)n) return TPLVM_ERR_INVALID_STRIDE;
  if (!(gamma > 0.0) || gamma > DBL_MAX) return TPLVM_ERR_INVALID_HYPERPARAMETER;
  if (!tplvm__all_finite(t, (size_t)n) || !tplvm__all_finite(s, (size_t)n_trans))
    return TPLVM_ERR_NOT_FINITE;
  for (i = 0; i < n; ++i) { /* v_i = 1 - w_i into the diagonal first, then the outer product */
    double w = 0.0;
    for (m = 0; m < n_trans; ++m) {
      double d = t[i] - s[m], e = exp(-0.5 * gamma * d * d);
      if (e > w) w = e;
    }
    g[(size_t)i * ldg + i] = 1.0 - w;
  }
  for (i = 0; i < n; ++i)
    for (j = 0; j < i; ++j)
      g[(size_t)i * ldg + j] = g[(size_t)j * ldg + i] = g[(size_t)i * ldg + i] *
                                                        g[(size_t)j * ldg + j];
  for (i = 0; i < n; ++i) g[(size_t)i * ldg + i] *= g[(size_t)i * ldg + i];
  return TPLVM_OK;
}

/* ============================================================================================
   >>impl-models
   ============================================================================================ */

/* Cyclic Jacobi eigen-decomposition of the symmetric m x m matrix a (destroyed). Eigenvectors
   go to the columns of v (m x m), eigenvalues to w, both sorted by decreasing eigenvalue. */
static void tplvm__jacobi_eig(int m, double *a, double *v, double *w) {
  int i, j, k, sweep;
  for (i = 0; i < m; ++i)
    for (j = 0; j < m; ++j) v[(size_t)i * m + j] = i == j ? 1.0 : 0.0;
  for (sweep = 0; sweep < 100; ++sweep) {
    double off = 0.0, tot = 0.0;
    for (i = 0; i < m; ++i)
      for (j = 0; j < m; ++j) {
        double e = a[(size_t)i * m + j] * a[(size_t)i * m + j];
        tot += e;
        if (i != j) off += e;
      }
    if (off <= 1e-30 * tot || off == 0.0) break;
    for (i = 0; i < m - 1; ++i)
      for (j = i + 1; j < m; ++j) {
        double aij = a[(size_t)i * m + j], aii, ajj, th, t, c, s;
        if (aij == 0.0) continue;
        aii = a[(size_t)i * m + i];
        ajj = a[(size_t)j * m + j];
        th = (ajj - aii) / (2.0 * aij);
        t = (th >= 0.0 ? 1.0 : -1.0) / (fabs(th) + sqrt(th * th + 1.0));
        c = 1.0 / sqrt(t * t + 1.0);
        s = t * c;
        for (k = 0; k < m; ++k) { /* rotate columns i, j then rows i, j */
          double aki = a[(size_t)k * m + i], akj = a[(size_t)k * m + j];
          a[(size_t)k * m + i] = c * aki - s * akj;
          a[(size_t)k * m + j] = s * aki + c * akj;
        }
        for (k = 0; k < m; ++k) {
          double aik = a[(size_t)i * m + k], ajk = a[(size_t)j * m + k];
          a[(size_t)i * m + k] = c * aik - s * ajk;
          a[(size_t)j * m + k] = s * aik + c * ajk;
        }
        for (k = 0; k < m; ++k) {
          double vki = v[(size_t)k * m + i], vkj = v[(size_t)k * m + j];
          v[(size_t)k * m + i] = c * vki - s * vkj;
          v[(size_t)k * m + j] = s * vki + c * vkj;
        }
      }
  }
  for (i = 0; i < m; ++i) w[i] = a[(size_t)i * m + i];
  for (i = 0; i < m; ++i) { /* selection sort, descending */
    int best = i;
    for (j = i + 1; j < m; ++j)
      if (w[j] > w[best]) best = j;
    if (best != i) {
      double t = w[i];
      w[i] = w[best];
      w[best] = t;
      for (k = 0; k < m; ++k) {
        t = v[(size_t)k * m + i];
        v[(size_t)k * m + i] = v[(size_t)k * m + best];
        v[(size_t)k * m + best] = t;
      }
    }
  }
}

/* Mixture weights use each activity's predictive variance on a subset of at most this many of
   its training inputs (evenly spaced): O(64^2) per frame however long the training data. */
#define TPLVM__MIX_MAX 64
#define TPLVM__MIX_PACKED (TPLVM__MIX_MAX * (TPLVM__MIX_MAX + 1) / 2)

/* Columns per block of a sparse term's M x N passes (tplvm__sp_pass). */
#define TPLVM__SP_BLOCK 1024

/* The sparse terms' workspace, for n inputs, mx inducing inputs and dw outputs at most. */
typedef struct tplvm__spw {
  double *u, *h, *t;         /* mx x n each: K_uf then V = L_uu^-1 K_uf; H_U; scratch */
  double *r;                 /* n x dw: Lambda^-1 Y, then R = C^-1 Y */
  double *lk, *la, *ai, *mm; /* mx x mx each: L_uu, L_A, A^-1 then H_K, A then scratch */
  double *gam;               /* mx x dw: A^-1 V Lambda^-1 Y */
  double *lam, *kff, *glam;  /* n each: Lambda, diag K_ff (then v_i A^-1 v_i), dL/dLambda */
  double *isq;               /* n: Lambda^-1/2 */
  double *zt, *dzt, *gz;     /* q x mx each; gz: a fixed Z's unused gradient (mx x q) */
  double *part;              /* per column block: its share in Z (mx x q) and in k_f's params */
} tplvm__spw;

struct tplvm_gplvm {
  tplvm_context ctx;
  tplvm__la la;
  int n, d, q;
  int scale_data, hyper_prior, constants;
  double lambda;
  tplvm_kernel kernel;  /* current hyperparameters */
  double *block;        /* every array below lives in this one allocation */
  double *y;            /* n x d, centred (and scaled) */
  double *mean, *scale; /* d each */
  double *x;            /* n x q, current latent positions */
  double *w;            /* n x n: K, its factor, K^-1, then dL/dK (the objective's buffer) */
  double *alpha;        /* n x d: K^-1 Y in the objective */
  double *xt, *dxt;     /* q x n each */
  double *kscr;         /* kernel row scratch */
  double *post_l;       /* n x n: Cholesky factor of K at the current parameters */
  double *post_alpha;   /* n x d: K^-1 Y at the current parameters */
  double post_jitter;
  /* dynamics (n_act == 0: none) */
  int n_act, n_seq, diff, fix_dyn, n_dyn_params;
  double dyn_w;     /* D/Q when balanced, else 1 */
  double dyn_floor; /* dynamics noise floor (variance), 0: none */
  int first_prior;  /* 1/2 |x_s1|^2 on each sequence's first frame */
  tplvm_kernel dkern[TPLVM_MAX_ACTIVITIES];
  int act_off[TPLVM_MAX_ACTIVITIES + 1]; /* pairs of activity a: pair_in[act_off[a]..a+1) */
  int *ib;                               /* integer allocation: the arrays below */
  int *seq_start, *seq_len, *seq_act;    /* n_seq each */
  int *pair_in;                          /* frame t of each pair (t, t+1), grouped by activity */
  double *kx;                            /* n x n: one activity's dynamics kernel buffer */
  double *zin, *zout, *za;               /* n x q each: X_in, Z, K^-1 Z */
  double *zt;                            /* q x n: X_in transposed */
  double *dpost_l;                       /* n x n: factors of every K_a, packed one after another */
  double *dpost_a;                       /* n x q: K_a^-1 Z_a at the current parameters */
  double *gbuf;                          /* packed gradient before it is handed out */
  double *dpost_xt;                      /* q x n: each activity's X_in transposed (q x n_a) */
  double *post_xt;                       /* q x n: X transposed at the current parameters */
  int mix_n[TPLVM_MAX_ACTIVITIES];       /* mixture-weight subset size of each activity */
  double *mix_xt;                        /* per activity q x TPLVM__MIX_MAX subset inputs */
  double *mix_linv;                      /* per activity packed rows of the subset's L^-1 */
  double *mix_tmp;                       /* TPLVM__MIX_MAX^2 scratch */
  double dyn_gth[TPLVM_KERNEL_MAX_PARAMS]; /* one activity's kernel-gradient contraction */
  /* locally linear prior (ll_k == 0: none) */
  int ll_k;
  double ll_inv_s2;     /* 1 / sigma^2 */
  unsigned char *ll_on; /* q flags: dimension c carries the prior */
  int *ll_nbr;          /* q x n x ll_k (rows of unused dimensions unset) */
  double *ll_w;         /* q x n x ll_k */
  double *ll_r;         /* n residuals */
  /* back-constraints (n_bc == 0: none) */
  int n_bc;
  double *bc_k;                             /* per back-constrained dimension, n x bc_s, in order */
  int bc_s;                                 /* columns of each: n, or the description's bc_cols */
  int bc_slot[TPLVM_MAX_LATENT];            /* dimension c -> its slot in bc_k, -1: free */
  double *bc_x;                             /* n x q latent positions from the parameters */
  double *u;                                /* packed parameters of the latent block + biases
                                            (+ the n phases when learnt) */
  int n_ph;                                 /* n with a learnable phase, else 0 */
  unsigned char bc_phase[TPLVM_MAX_LATENT]; /* dimension c -> TPLVM_PHASE_* of its kernel */
  double ph_gamma;
  /* sparse approximations (sp_type 0: none): the pose GP on sp_m inducing inputs (0: exact),
     activity a's on dz_m[a] (0: exact) */
  int sp_type, sp_fix, sp_m;
  double sp_jit;                        /* K_uu's relative jitter (0: none) */
  int dz_m[TPLVM_MAX_ACTIVITIES];       /* inducing inputs of each activity */
  int dz_off[TPLVM_MAX_ACTIVITIES + 1]; /* activity a's rows of dz */
  double *z, *dz;                       /* sp_m x q; dz_off[n_act] x q: the current inputs */
  double *post_la;                      /* sp_m x sp_m: the pose posterior's L_A */
  int pb_n;                             /* the pose posterior's basis: n points, or sp_m */
  int db_off[TPLVM_MAX_ACTIVITIES + 1]; /* each activity's posterior basis in dpost_xt, _a */
  tplvm__spw spw;
};

/* Where the learnt inducing inputs start in the packed vector. */
static size_t tplvm__zoff(const tplvm_gplvm *m) {
  return (size_t)m->n * m->q + (size_t)m->kernel.n_params +
         (m->fix_dyn ? 0u : (size_t)m->n_act * m->n_dyn_params);
}

/* Inducing inputs at packed parameters p: the pose GP's, activity a's (the model's own when
   they are fixed). */
static const double *tplvm__zp(const tplvm_gplvm *m, const double *p) {
  return m->sp_fix ? m->z : p + tplvm__zoff(m);
}
static const double *tplvm__dzp(const tplvm_gplvm *m, const double *p, int a) {
  return (m->sp_fix ? m->dz : p + tplvm__zoff(m) + (size_t)m->sp_m * m->q) +
         (size_t)m->dz_off[a] * m->q;
}
/* Entries of the learnt inducing inputs in the packed vector. */
static int tplvm__nz(const tplvm_gplvm *m) {
  return m->sp_fix ? 0 : (m->sp_m + m->dz_off[m->n_act]) * m->q;
}

/* Principal components of the centred n x d data y into x (n x q), each column scaled to unit
   variance, signs fixed so the largest loading is positive. Dimensions beyond the data's rank
   get small fixed values (1e-2 scale), not rounding noise blown up to unit variance. */
static tplvm_result tplvm__pca(const tplvm_context *ctx, const tplvm__la *la, int n, int d, int q,
                               const double *y, double *x) {
  int mm = d <= n ? d : n, i, c, j;
  double *a = (double *)tplvm__alloc(ctx, (2u * (size_t)mm * mm + mm) * sizeof(double));
  double *v, *w;
  if (!a) return TPLVM__FAIL(ctx, TPLVM_ERR_OUT_OF_MEMORY, "gplvm: PCA scratch");
  v = a + (size_t)mm * mm;
  w = v + (size_t)mm * mm;
  if (d <= n) { /* covariance d x d, x = Y V */
    tplvm__la_gemm(la, 1, 0, d, d, n, 1.0 / n, y, (size_t)d, y, (size_t)d, 0.0, a, (size_t)d);
    tplvm__jacobi_eig(d, a, v, w);
    for (i = 0; i < n; ++i)
      for (c = 0; c < q; ++c) {
        double s = 0.0;
        for (j = 0; j < d; ++j) s += y[(size_t)i * d + j] * v[(size_t)j * d + c];
        x[(size_t)i * q + c] = s;
      }
  } else { /* Gram n x n: the principal scores are its eigenvectors */
    tplvm__la_gemm(la, 0, 1, n, n, d, 1.0, y, (size_t)d, y, (size_t)d, 0.0, a, (size_t)n);
    tplvm__jacobi_eig(n, a, v, w);
    for (i = 0; i < n; ++i) /* beyond the n available components (q > n): zeros */
      for (c = 0; c < q; ++c) x[(size_t)i * q + c] = c < n ? v[(size_t)i * n + c] : 0.0;
  }
  for (c = 0; c < q; ++c) { /* beyond the data's rank: small fixed values that break symmetry */
    double mu = 0.0, var = 0.0, big = 0.0, sg, top = w[0] > 0.0 ? w[0] : 0.0;
    for (i = 0; i < n; ++i) mu += x[(size_t)i * q + c];
    mu /= n;
    for (i = 0; i < n; ++i) {
      double e = x[(size_t)i * q + c] - mu;
      var += e * e;
      if (fabs(e) > fabs(big)) big = e;
    }
    var /= n;
    if (c >= mm || !(w[c] > 1e-12 * top)) { /* (a zero column would get zero gradients) */
      for (i = 0; i < n; ++i) x[(size_t)i * q + c] = 1e-2 * sin(1.0 + 0.7548776662 * i * (c + 1));
      continue;
    }
    sg = (big < 0.0 ? -1.0 : 1.0) / (var > 1e-300 ? sqrt(var) : 1.0);
    for (i = 0; i < n; ++i) x[(size_t)i * q + c] = (x[(size_t)i * q + c] - mu) * sg;
  }
  tplvm__free(ctx, a);
  return TPLVM_OK;
}

/* ---- sparse GP terms (NOTES: sparse approximations) ---- */

/* The white-free part kf of a kernel k whose root is SUM(subtree, WHITE leaf), either order:
   the subtree's nodes renumbered in their order, map[i] the index in k->log_params of kf's
   parameter i, *wp the WHITE's. TPLVM_ERR_SPARSE_KERNEL for any other form. */
static tplvm_result tplvm__kernel_split_white(const tplvm_kernel *k, tplvm_kernel *kf, int *map,
                                              int *wp) {
  int in[TPLVM_KERNEL_MAX_NODES], idx[TPLVM_KERNEL_MAX_NODES], root = k->n_nodes - 1, a, b, t, i;
  const tplvm_kernel_node *r = &k->node[root];
  if (r->type != TPLVM_KERNEL_SUM) return TPLVM_ERR_SPARSE_KERNEL;
  a = r->a;
  b = r->b;
  if (k->node[b].type != TPLVM_KERNEL_WHITE) {
    int s = a;
    a = b;
    b = s;
  }
  if (k->node[b].type != TPLVM_KERNEL_WHITE) return TPLVM_ERR_SPARSE_KERNEL;
  memset(in, 0, sizeof in);
  in[a] = 1;
  for (t = a; t >= 0; --t) /* children come before their parents */
    if (in[t] && k->node[t].param < 0) in[k->node[t].a] = in[k->node[t].b] = 1;
  tplvm_kernel_init(kf);
  for (t = 0; t <= a; ++t) {
    const tplvm_kernel_node *nd = &k->node[t];
    tplvm_kernel_node *o;
    if (!in[t]) continue;
    if (nd->type == TPLVM_KERNEL_WHITE) return TPLVM_ERR_SPARSE_KERNEL;
    idx[t] = kf->n_nodes;
    o = &kf->node[kf->n_nodes++];
    o->type = nd->type;
    o->a = nd->param < 0 ? idx[nd->a] : -1;
    o->b = nd->param < 0 ? idx[nd->b] : -1;
    o->param = nd->param < 0 ? -1 : kf->n_params;
    o->dims = nd->dims;
    for (i = 0; nd->param >= 0 && i < tplvm__kernel_nparams(nd); ++i) {
      map[kf->n_params] = nd->param + i;
      kf->log_params[kf->n_params++] = k->log_params[nd->param + i];
    }
  }
  *wp = k->node[b].param;
  return TPLVM_OK;
}

static size_t tplvm__spw_layout(tplvm__spw *w, tplvm__carve *c, size_t n, size_t mx, size_t dw,
                                size_t q) {
  size_t at = c->at;
  w->u = tplvm__take(c, mx * n);
  w->h = tplvm__take(c, mx * n);
  w->t = tplvm__take(c, mx * n);
  w->r = tplvm__take(c, n * dw);
  w->lk = tplvm__take(c, mx * mx);
  w->la = tplvm__take(c, mx * mx);
  w->ai = tplvm__take(c, mx * mx);
  w->mm = tplvm__take(c, mx * mx);
  w->gam = tplvm__take(c, mx * dw);
  w->lam = tplvm__take(c, n);
  w->kff = tplvm__take(c, n);
  w->glam = tplvm__take(c, n);
  w->isq = tplvm__take(c, n);
  w->zt = tplvm__take(c, q * mx);
  w->dzt = tplvm__take(c, q * mx);
  w->gz = tplvm__take(c, q * mx);
  w->part = tplvm__take(
      c, (n + TPLVM__SP_BLOCK - 1) / TPLVM__SP_BLOCK * (mx * q + TPLVM_KERNEL_MAX_PARAMS));
  return c->at - at;
}

/* One sparse GP term: kernel k (= kf + WHITE) on n inputs x (n x q; xt its transpose q x n)
   with outputs y (n x dw) and inducing inputs z (mz x q). */
typedef struct tplvm__sgp {
  int type, n, q, mz, dw;
  const double *x, *xt, *y, *z;
  tplvm_kernel kf;
  int map[TPLVM_KERNEL_MAX_PARAMS], wp;
  tplvm__kplan plan;
  double s2, eps, trace; /* noise variance, K_uu's jitter, tr(K_ff - Q_ff) */
} tplvm__sgp;

/* The pose term's GP: latent points x (m->xt their transpose), the data, inducing inputs z. */
static void tplvm__sgp_pose(const tplvm_gplvm *m, const double *x, const double *z, tplvm__sgp *g) {
  g->type = m->sp_type;
  g->n = m->n;
  g->q = m->q;
  g->mz = m->sp_m;
  g->dw = m->d;
  g->x = x;
  g->xt = m->xt;
  g->y = m->y;
  g->z = z;
}

/* An activity's GP: its na pairs gathered in m->zin, zt, zout, mz inducing inputs z. */
static void tplvm__sgp_dyn(const tplvm_gplvm *m, int na, int mz, const double *z, tplvm__sgp *g) {
  g->type = m->sp_type;
  g->n = na;
  g->q = m->q;
  g->mz = mz;
  g->dw = m->q;
  g->x = m->zin;
  g->xt = m->zt;
  g->y = m->zout;
  g->z = z;
}

/* The M x N passes of a term run over fixed blocks of TPLVM__SP_BLOCK columns, as tasks of the
   model's parallel hook when it has one: a column's values never depend on the blocks, and
   what sums over columns (the K_uf contraction's shares in Z and the hyperparameters) is
   summed per block, then over the blocks in order, so every thread count gives the same bits. */
enum {
  TPLVM__SP_KUF,   /* u = K_uf */
  TPLVM__SP_COLSQ, /* out[i] = sum_j src_ji^2 */
  TPLVM__SP_SCALE, /* h_ji = u_ji isq_i */
  TPLVM__SP_COPY,  /* h = u */
  TPLVM__SP_FITC,  /* t_ji = u_ji glam_i */
  TPLVM__SP_HU,    /* h_ji = dw h_ji / lambda_i (- 2 t_ji) (- dw / s^2 u_ji) */
  TPLVM__SP_GRAD   /* the K_uf contraction */
};

typedef struct tplvm__sp_job {
  tplvm_gplvm *m;
  tplvm__sgp *g;
  tplvm__spw *w;
  int phase;
  double wt;
  const double *src;
  double *out, *dxt;
} tplvm__sp_job;

static void tplvm__sp_task(void *arg, int b) {
  const tplvm__sp_job *J = (const tplvm__sp_job *)arg;
  tplvm__sgp *g = J->g;
  tplvm__spw *w = J->w;
  int n = g->n, mz = g->mz, q = g->q, i0 = b * TPLVM__SP_BLOCK, nc, i, j, c, nf = g->kf.n_nodes;
  size_t nn = (size_t)n;
  nc = n - i0 < TPLVM__SP_BLOCK ? n - i0 : TPLVM__SP_BLOCK;
  switch (J->phase) {
    case TPLVM__SP_KUF: { /* z_j against the block's x_i; scratch: the block's share of kscr */
      tplvm__krow row;
      double *scr = J->m->kscr + tplvm__kernel_scratch(&g->kf) * (size_t)i0;
      tplvm__krow_init(&g->kf, nc, scr, &row);
      row.m = nc;
      row.diag = -1;
      for (j = 0; j < mz; ++j) {
        tplvm__kernel_row(&g->kf, &g->plan, q, g->z + (size_t)j * q, 1, g->xt + i0, nn, &row);
        memcpy(w->u + (size_t)j * nn + i0, tplvm__krow_root(&g->kf, &row),
               (size_t)nc * sizeof(double));
      }
    } break;
    case TPLVM__SP_COLSQ:
      for (i = 0; i < nc; ++i) J->out[i0 + i] = 0.0;
      for (j = 0; j < mz; ++j) {
        const double *sj = J->src + (size_t)j * nn + i0;
        double *o = J->out + i0;
        for (i = 0; i < nc; ++i) o[i] += sj[i] * sj[i];
      }
      break;
    case TPLVM__SP_SCALE:
      for (j = 0; j < mz; ++j) {
        const double *vj = w->u + (size_t)j * nn + i0, *is = w->isq + i0;
        double *hj = w->h + (size_t)j * nn + i0;
        for (i = 0; i < nc; ++i) hj[i] = vj[i] * is[i];
      }
      break;
    case TPLVM__SP_COPY:
      for (j = 0; j < mz; ++j)
        memcpy(w->h + (size_t)j * nn + i0, w->u + (size_t)j * nn + i0, (size_t)nc * sizeof(double));
      break;
    case TPLVM__SP_FITC:
      for (j = 0; j < mz; ++j) {
        const double *vj = w->u + (size_t)j * nn + i0, *gl = w->glam + i0;
        double *tj = w->t + (size_t)j * nn + i0;
        for (i = 0; i < nc; ++i) tj[i] = vj[i] * gl[i];
      }
      break;
    case TPLVM__SP_HU: {
      const int fitc = g->type == TPLVM_SPARSE_FITC, vfe = g->type == TPLVM_SPARSE_VFE;
      for (j = 0; j < mz; ++j) {
        double *hj = w->h + (size_t)j * nn + i0;
        const double *vj = w->u + (size_t)j * nn + i0, *tj = w->t + (size_t)j * nn + i0,
                     *lam = w->lam + i0;
        for (i = 0; i < nc; ++i) hj[i] *= g->dw / lam[i];
        if (fitc)
          for (i = 0; i < nc; ++i) hj[i] -= 2.0 * tj[i];
        if (vfe)
          for (i = 0; i < nc; ++i) hj[i] -= g->dw / g->s2 * vj[i];
      }
    } break;
    default: { /* K_uf's contraction: dxt in the block, the block's partials of dz and theta */
      tplvm__krow row;
      double *scr = J->m->kscr + tplvm__kernel_scratch(&g->kf) * (size_t)i0, *adj, *ca, *cb, *cw;
      double *part = w->part + (size_t)b * ((size_t)mz * q + TPLVM_KERNEL_MAX_PARAMS);
      double *dthf = part + (size_t)mz * q;
      tplvm__krow_init(&g->kf, nc, scr, &row);
      adj = scr + (size_t)nf * nc;
      row.r2 = adj + (size_t)nf * nc;
      row.dot = row.r2 + nc;
      ca = row.dot + nc;
      cb = ca + nc;
      cw = cb + nc;
      row.m = nc;
      row.diag = -1;
      memset(dthf, 0, TPLVM_KERNEL_MAX_PARAMS * sizeof(double));
      for (j = 0; j < mz; ++j) {
        const double *zj = g->z + (size_t)j * q, *hj = w->h + (size_t)j * nn + i0;
        double *root_adj = adj + (size_t)(nf - 1) * nc;
        int has;
        for (i = 0; i < nc; ++i) root_adj[i] = J->wt * hj[i];
        tplvm__kernel_row(&g->kf, &g->plan, q, zj, 1, g->xt + i0, nn, &row);
        has = tplvm__kernel_row_reverse(&g->kf, &g->plan, &row, root_adj, adj, ca, cb, cw, dthf);
        for (c = 0; c < q; ++c) {
          const double *xc = g->xt + (size_t)c * nn + i0,
                       *cc = tplvm__ca_dim(&g->plan, has, c, nc, ca, cw, row.r2);
          double *dc = J->dxt + (size_t)c * nn + i0, sacc = 0.0;
          if (cc) sacc = tplvm__pair_contract(nc, cc, zj[c], xc, dc);
          if (has & 2)
            for (i = 0; i < nc; ++i) {
              sacc += cb[i] * xc[i];
              dc[i] += cb[i] * zj[c];
            }
          part[(size_t)j * q + c] = sacc;
        }
      }
    } break;
  }
}

/* One pass over the blocks of a term's columns. */
static void tplvm__sp_pass(tplvm__sp_job *J, int phase) {
  int nb = (J->g->n + TPLVM__SP_BLOCK - 1) / TPLVM__SP_BLOCK, b;
  const tplvm_parallel *par = J->m->la.par;
  J->phase = phase;
  if (par && par->run && nb > 1) {
    par->run(tplvm__sp_task, J, nb, par->user_data);
    return;
  }
  for (b = 0; b < nb; ++b) tplvm__sp_task(J, b);
}

/* Factors and value of a term: L_uu, V, Lambda, L_A and gamma into w; returns the term,
   dw/2 ln|C| + 1/2 tr(C^-1 Y Y^T) (+ dw/(2 s^2) tr(K_ff - Q_ff) for VFE), in *val. */
static tplvm_result tplvm__sparse_core(tplvm_gplvm *m, tplvm__sgp *g, const tplvm_kernel *k,
                                       tplvm__spw *w, double *val) {
  int n = g->n, q = g->q, mz = g->mz, dw = g->dw, i, c;
  size_t nn = (size_t)n;
  double md = 0.0, logdet = 0.0, yly = 0.0, quad = 0.0;
  tplvm__kplan full;
  tplvm__sp_job J;
  tplvm__kernel_split_white(k, &g->kf, g->map, &g->wp); /* the form is checked at create */
  tplvm__kernel_plan(&g->kf, &g->plan);
  tplvm__kernel_plan(k, &full);
  g->s2 = 1.0 / full.theta[g->wp];
  J.m = m;
  J.g = g;
  J.w = w;
  /* K_uu + eps I, eps = jitter x its mean diagonal; its factor */
  tplvm__transpose(mz, q, g->z, (size_t)q, w->zt, (size_t)mz);
  tplvm__kernel_cross_rows(&g->kf, &g->plan, mz, mz, q, g->z, (size_t)q, w->zt, w->lk, (size_t)mz,
                           m->kscr);
  for (i = 0; i < mz; ++i) md += w->lk[(size_t)i * mz + i];
  g->eps = m->sp_jit * md / mz;
  for (i = 0; i < mz; ++i) w->lk[(size_t)i * mz + i] += g->eps;
  if (tplvm__la_chol(&m->la, mz, w->lk, (size_t)mz)) return TPLVM_ERR_NOT_PD;
  /* V = L_uu^-1 K_uf */
  tplvm__sp_pass(&J, TPLVM__SP_KUF);
  tplvm__la_trsm(&m->la, 0, mz, n, w->lk, (size_t)mz, w->u, nn);
  /* Lambda: s^2, plus diag(K_ff - Q_ff) for FITC; Q_ff's diagonal is |v_i|^2 */
  g->trace = 0.0;
  for (i = 0; i < n; ++i) w->lam[i] = g->s2;
  if (g->type != TPLVM_SPARSE_DTC) {
    tplvm__kernel_diag(&g->kf, &g->plan, n, q, g->x, (size_t)q, 0, w->kff);
    J.src = w->u;
    J.out = w->glam;
    tplvm__sp_pass(&J, TPLVM__SP_COLSQ);
    for (i = 0; i < n; ++i) {
      double dif = w->kff[i] - w->glam[i];
      if (g->type == TPLVM_SPARSE_FITC)
        w->lam[i] += dif > 0.0 ? dif : 0.0; /* rounding can leave it a hair below zero */
      else
        g->trace += dif;
    }
  }
  /* A = I + V Lambda^-1 V^T (kept in mm), its factor: ln|C| = ln|A| + ln|Lambda| */
  for (i = 0; i < n; ++i) {
    w->isq[i] = 1.0 / sqrt(w->lam[i]);
    logdet += log(w->lam[i]);
  }
  tplvm__sp_pass(&J, TPLVM__SP_SCALE);
  tplvm__la_syrk(&m->la, mz, n, 1.0, w->h, nn, 0.0, w->la, (size_t)mz);
  for (i = 0; i < mz; ++i) {
    w->la[(size_t)i * mz + i] += 1.0;
    memcpy(w->mm + (size_t)i * mz, w->la + (size_t)i * mz, ((size_t)i + 1) * sizeof(double));
  }
  if (tplvm__la_chol(&m->la, mz, w->la, (size_t)mz)) return TPLVM_ERR_NOT_PD;
  logdet += tplvm__logdet_factor(mz, w->la, (size_t)mz);
  /* tr(C^-1 Y Y^T) = sum y_i^2 / lambda_i - |L_A^-1 V Lambda^-1 Y|^2; gamma = A^-1 V Lambda^-1 Y */
  for (i = 0; i < n; ++i)
    for (c = 0; c < dw; ++c) {
      double y = g->y[(size_t)i * dw + c], ry = y / w->lam[i];
      w->r[(size_t)i * dw + c] = ry;
      yly += y * ry;
    }
  tplvm__la_gemm(&m->la, 0, 0, mz, dw, n, 1.0, w->u, nn, w->r, (size_t)dw, 0.0, w->gam, (size_t)dw);
  tplvm__la_trsm(&m->la, 0, mz, dw, w->la, (size_t)mz, w->gam, (size_t)dw);
  for (i = 0; i < mz * dw; ++i) quad += w->gam[i] * w->gam[i];
  tplvm__la_trsm(&m->la, 1, mz, dw, w->la, (size_t)mz, w->gam, (size_t)dw);
  *val = 0.5 * dw * logdet + 0.5 * (yly - quad);
  if (g->type == TPLVM_SPARSE_VFE) *val += 0.5 * dw * g->trace / g->s2;
  return TPLVM_OK;
}

/* The gradient of a term after tplvm__sparse_core, times wt: added to dxt (q x n, the inputs)
   and dth (k's log parameters); written to dz (mz x q) and dy (optional, n x dw, the outputs).
   With C = Q_ff + Lambda and R = C^-1 Y, in terms of the factors (L = L_uu):
     dL/dK_uf = L^-T [dw A^-1 V Lambda^-1 - gamma R^T] (+ FITC -2 V diag(g_lam), VFE -dw/s^2 V)
     dL/dK_uu = L^-T [1/2 gamma gamma^T - dw/2 (I - A^-1)] L^-1 (+ FITC V diag(g_lam) V^T,
                VFE dw/2 (A - I) between the same factors)
     dL/dlambda_i = g_lam,i = 1/2 [dw (1/lambda_i - v_i^T A^-1 v_i / lambda_i^2) - |r_i|^2]
   FITC's lambda_i = s^2 + k_ii - |v_i|^2 carries g_lam to K_ff, K_uf and K_uu (the terms in
   brackets above); VFE adds its trace term's; both end in s^2 and the WHITE's parameter. */
static void tplvm__sparse_grad(tplvm_gplvm *m, tplvm__sgp *g, tplvm__spw *w, double wt, double *dxt,
                               double *dz, double *dy, double *dth) {
  int n = g->n, q = g->q, mz = g->mz, dw = g->dw, i, j, c, b, nf = g->kf.n_params;
  int nb = (n + TPLVM__SP_BLOCK - 1) / TPLVM__SP_BLOCK;
  size_t nn = (size_t)n, mm2 = (size_t)mz * mz, pst = (size_t)mz * q + TPLVM_KERNEL_MAX_PARAMS;
  double gs2 = 0.0, dthf[TPLVM_KERNEL_MAX_PARAMS], dtk[TPLVM_KERNEL_MAX_PARAMS];
  const int fitc = g->type == TPLVM_SPARSE_FITC, vfe = g->type == TPLVM_SPARSE_VFE;
  tplvm__sp_job J;
  J.m = m;
  J.g = g;
  J.w = w;
  J.wt = wt;
  J.dxt = dxt;
  /* R = Lambda^-1 (Y - V^T gamma) */
  memcpy(w->r, g->y, nn * dw * sizeof(double));
  tplvm__la_gemm(&m->la, 1, 0, n, dw, mz, -1.0, w->u, nn, w->gam, (size_t)dw, 1.0, w->r,
                 (size_t)dw);
  for (i = 0; i < n; ++i)
    for (c = 0; c < dw; ++c) w->r[(size_t)i * dw + c] /= w->lam[i];
  /* h = L_A^-1 V: v_i^T A^-1 v_i = |h_i|^2 (into kff), then h = A^-1 V */
  tplvm__sp_pass(&J, TPLVM__SP_COPY);
  tplvm__la_trsm(&m->la, 0, mz, n, w->la, (size_t)mz, w->h, nn);
  J.src = w->h;
  J.out = w->kff;
  tplvm__sp_pass(&J, TPLVM__SP_COLSQ);
  tplvm__la_trsm(&m->la, 1, mz, n, w->la, (size_t)mz, w->h, nn);
  for (i = 0; i < n; ++i) {
    double rr = 0.0, il = 1.0 / w->lam[i];
    for (c = 0; c < dw; ++c) rr += w->r[(size_t)i * dw + c] * w->r[(size_t)i * dw + c];
    w->glam[i] = 0.5 * (dw * (il - w->kff[i] * il * il) - rr);
    gs2 += w->glam[i];
  }
  /* H_K (full, in ai) = dw/2 A^-1 - dw/2 I + 1/2 gamma gamma^T (+ FITC, VFE terms) */
  memcpy(w->ai, w->la, mm2 * sizeof(double));
  tplvm__la_inverse(&m->la, mz, w->ai, (size_t)mz);
  for (i = 0; i < mz; ++i)
    for (j = 0; j <= i; ++j) {
      double v = 0.5 * dw * w->ai[(size_t)i * mz + j] - (i == j ? 0.5 * dw : 0.0);
      if (vfe) v += 0.5 * dw * (w->mm[(size_t)i * mz + j] - (i == j ? 1.0 : 0.0));
      w->ai[(size_t)i * mz + j] = w->ai[(size_t)j * mz + i] = v;
    }
  tplvm__la_gemm(&m->la, 0, 1, mz, mz, dw, 0.5, w->gam, (size_t)dw, w->gam, (size_t)dw, 1.0, w->ai,
                 (size_t)mz);
  if (fitc) { /* t = V diag(g_lam); H_K += t V^T */
    tplvm__sp_pass(&J, TPLVM__SP_FITC);
    tplvm__la_gemm(&m->la, 0, 1, mz, mz, n, 1.0, w->t, nn, w->u, nn, 1.0, w->ai, (size_t)mz);
  }
  /* H_U (in h) = dw A^-1 V Lambda^-1 - gamma R^T (- 2 t FITC, - dw/s^2 V VFE) */
  tplvm__sp_pass(&J, TPLVM__SP_HU);
  tplvm__la_gemm(&m->la, 0, 1, mz, n, dw, -1.0, w->gam, (size_t)dw, w->r, (size_t)dw, 1.0, w->h,
                 nn);
  /* G_U = L^-T H_U (times wt); G_K = L^-T H_K L^-1, symmetrised, plus the jitter's share */
  tplvm__la_trsm(&m->la, 1, mz, n, w->lk, (size_t)mz, w->h, nn);
  tplvm__la_trsm(&m->la, 1, mz, mz, w->lk, (size_t)mz, w->ai, (size_t)mz);
  tplvm__transpose(mz, mz, w->ai, (size_t)mz, w->mm, (size_t)mz);
  tplvm__la_trsm(&m->la, 1, mz, mz, w->lk, (size_t)mz, w->mm, (size_t)mz);
  {
    double tr = 0.0;
    for (i = 0; i < mz; ++i)
      for (j = 0; j <= i; ++j)
        w->ai[(size_t)i * mz + j] = 0.5 * wt *
                                    (w->mm[(size_t)i * mz + j] + w->mm[(size_t)j * mz + i]);
    for (i = 0; i < mz; ++i) tr += w->ai[(size_t)i * mz + i];
    for (i = 0; i < mz; ++i) w->ai[(size_t)i * mz + i] += m->sp_jit * tr / mz; /* d eps/dK_ii */
  }
  /* the noise: dL/ds^2, and d s^2 / d ln theta = -s^2 */
  if (vfe) gs2 -= 0.5 * dw * g->trace / (g->s2 * g->s2);
  dth[g->wp] += -wt * g->s2 * gs2;
  /* contractions with the kernel: K_uf by column blocks, their partials summed in order */
  tplvm__sp_pass(&J, TPLVM__SP_GRAD);
  memset(dthf, 0, sizeof dthf);
  memset(dz, 0, (size_t)mz * q * sizeof(double));
  for (b = 0; b < nb; ++b) {
    const double *part = w->part + (size_t)b * pst;
    for (i = 0; i < mz * q; ++i) dz[i] += part[i];
    for (i = 0; i < nf; ++i) dthf[i] += part[(size_t)mz * q + i];
  }
  /* K_uu */
  tplvm__kernel_grad_sym(&g->kf, &g->plan, mz, q, w->zt, w->ai, (size_t)mz, 1, w->dzt, dtk,
                         m->kscr);
  for (i = 0; i < nf; ++i) dthf[i] += dtk[i];
  for (j = 0; j < mz; ++j)
    for (c = 0; c < q; ++c) dz[(size_t)j * q + c] += w->dzt[(size_t)c * mz + j];
  /* diag K_ff (FITC through Lambda, VFE through its trace term) */
  if (fitc || vfe)
    for (i = 0; i < n; ++i) {
      double val[TPLVM_KERNEL_MAX_NODES], ad[TPLVM_KERNEL_MAX_NODES], r2, dot, a1, b1, w1;
      const double *xi = g->x + (size_t)i * q;
      tplvm__krow one;
      int has;
      one.val = val;
      one.r2 = &r2;
      one.dot = &dot;
      one.m = 1;
      one.diag = -1;
      tplvm__kernel_row(&g->kf, &g->plan, q, xi, 1, xi, 1, &one);
      ad[g->kf.n_nodes - 1] = wt * (fitc ? w->glam[i] : 0.5 * dw / g->s2);
      has = tplvm__kernel_row_reverse(&g->kf, &g->plan, &one, &ad[g->kf.n_nodes - 1], ad, &a1, &b1,
                                      &w1, dthf);
      if (has & 2)
        for (c = 0; c < q; ++c) dxt[(size_t)c * nn + i] += 2.0 * b1 * xi[c];
    }
  for (i = 0; i < nf; ++i) dth[g->map[i]] += dthf[i];
  if (dy)
    for (i = 0; i < n * dw; ++i) dy[i] = wt * w->r[i];
}

/* After tplvm__sparse_core: the posterior a prediction needs, L_uu and L_A (mz x mz each) and
   the weights beta = L_uu^-T gamma (mz x dw), mean(x*) = k_f(x*, Z) beta. */
static void tplvm__sparse_keep(tplvm_gplvm *m, const tplvm__sgp *g, const tplvm__spw *w, double *l,
                               double *la, double *beta) {
  size_t mm2 = (size_t)g->mz * g->mz;
  memcpy(l, w->lk, mm2 * sizeof(double));
  memcpy(la, w->la, mm2 * sizeof(double));
  memcpy(beta, w->gam, (size_t)g->mz * g->dw * sizeof(double));
  tplvm__la_trsm(&m->la, 1, g->mz, g->dw, l, (size_t)g->mz, beta, (size_t)g->dw);
}

/* ---- dynamics (GPDM, paper Eq. 2) ---- */

/* Gather activity a's pairs from x: inputs zin (na x q) and their transpose zt (q x na), and
   outputs zout = x_t+1 (or x_t+1 - x_t). Returns na. */
static int tplvm__dyn_gather(const tplvm_gplvm *m, int a, const double *x, double *zin,
                             double *zout, double *zt) {
  int off = m->act_off[a], na = m->act_off[a + 1] - off, q = m->q, r, c;
  for (r = 0; r < na; ++r) {
    const double *xt0 = x + (size_t)m->pair_in[off + r] * q, *xt1 = xt0 + q;
    for (c = 0; c < q; ++c) {
      zin[(size_t)r * q + c] = xt0[c];
      zout[(size_t)r * q + c] = m->diff ? xt1[c] - xt0[c] : xt1[c];
      zt[(size_t)c * na + r] = xt0[c];
    }
  }
  return na;
}

/* The noise floor's one-sided prior on kernel k's WHITE leaves (see tplvm_dynamics_desc):
   returns sum k/2 (ln theta + ln floor)^2 over precisions theta > 1/floor; adds its gradient
   in the log parameters to g (optional). */
static double tplvm__noise_floor(const tplvm_kernel *k, double floor, double stiff, double *g) {
  double val = 0.0, top = -log(floor);
  int i;
  for (i = 0; i < k->n_nodes; ++i)
    if (k->node[i].type == TPLVM_KERNEL_WHITE) {
      int j = k->node[i].param;
      double e = k->log_params[j] - top;
      if (e <= 0.0) continue;
      val += 0.5 * stiff * e * e;
      if (g) g[j] += stiff * e;
    }
  return val;
}

/* Adds L_dyn at latent x with dynamics kernels dk to *f; with gx (n x q), adds its gradient
   with respect to x to gx and writes the hyperparameter gradient to gth (n_act blocks of
   n_dyn_params, only when the hyperparameters are learnt). */
static tplvm_result tplvm__dyn_sparse(tplvm_gplvm *m, int a, int na, const double *z,
                                      const tplvm_kernel *dk, double *f, double *gx, double *gz);

static tplvm_result tplvm__dyn_objective(tplvm_gplvm *m, const double *x, const double *p,
                                         const tplvm_kernel *dk, double *f, double *gx, double *gth,
                                         double *gzb) {
  static const double LN2PI = 1.8378770664093454836;
  int a, r, c, q = m->q, s;
  double val = 0.0, w = m->dyn_w;
  for (a = 0; a < m->n_act; ++a) {
    tplvm__kplan plan;
    int na = tplvm__dyn_gather(m, a, x, m->zin, m->zout, m->zt), off = m->act_off[a], i;
    double logdet, tr = 0.0;
    size_t nq = (size_t)na * q;
    if (!m->fix_dyn) { /* the hyperprior sum ln alpha, also for an activity without pairs */
      double *gt = gth ? gth + (size_t)a * m->n_dyn_params : NULL;
      if (gt) memset(gt, 0, (size_t)m->n_dyn_params * sizeof(double));
      if (m->hyper_prior)
        for (i = 0; i < dk[a].n_params; ++i) {
          val += dk[a].log_params[i];
          if (gt) gt[i] = 1.0;
        }
      if (m->dyn_floor > 0.0)
        val += tplvm__noise_floor(&dk[a], m->dyn_floor, 10.0 * q * (na > 1 ? na : 1) * w, gt);
    }
    if (!na) continue;
    if (m->dz_m[a]) { /* the activity's sparse form, its gradient in its inducing inputs */
      tplvm_result rs =
          tplvm__dyn_sparse(m, a, na, tplvm__dzp(m, p, a), dk, &val, gx,
                            gzb ? gzb + ((size_t)m->sp_m + m->dz_off[a]) * q : m->spw.gz);
      if (rs < 0) return rs;
      if (m->constants) val += 0.5 * (double)nq * LN2PI;
      if (gx && !m->fix_dyn)
        for (i = 0; i < dk[a].n_params; ++i) gth[(size_t)a * m->n_dyn_params + i] += m->dyn_gth[i];
      continue;
    }
    tplvm__kernel_plan(&dk[a], &plan);
    tplvm__kernel_sym(&dk[a], &plan, na, q, m->zt, m->kx, (size_t)na, 0, m->kscr);
    if (tplvm__la_chol(&m->la, na, m->kx, (size_t)na)) return TPLVM_ERR_NOT_PD;
    logdet = tplvm__logdet_factor(na, m->kx, (size_t)na);
    if (gx) {
      tplvm__la_inverse(&m->la, na, m->kx, (size_t)na);
      tplvm__la_gemm(&m->la, 0, 0, na, q, na, 1.0, m->kx, (size_t)na, m->zout, (size_t)q, 0.0,
                     m->za, (size_t)q);
      for (i = 0; i < (int)nq; ++i) tr += m->zout[i] * m->za[i];
    } else {
      memcpy(m->za, m->zout, nq * sizeof(double));
      tplvm__la_trsm(&m->la, 0, na, q, m->kx, (size_t)na, m->za, (size_t)q);
      for (i = 0; i < (int)nq; ++i) tr += m->za[i] * m->za[i];
    }
    /* Eq. 2: Q/2 ln|K_X| + 1/2 tr(K_X^-1 Z Z^T), weighted by D/Q when balanced */
    val += w * (0.5 * q * logdet + 0.5 * tr);
    if (m->constants) val += 0.5 * (double)nq * LN2PI;
    if (!gx) continue;
    /* dL/dK_a = w/2 (Q K^-1 - K^-1 Z Z^T K^-1), lower triangle */
    for (i = 0; i < na; ++i) {
      double *ki = m->kx + (size_t)i * na;
      for (c = 0; c <= i; ++c) ki[c] *= 0.5 * w * q;
    }
    tplvm__la_syrk(&m->la, na, q, -0.5 * w, m->za, (size_t)q, 1.0, m->kx, (size_t)na);
    tplvm__kernel_grad_sym(&dk[a], &plan, na, q, m->zt, m->kx, (size_t)na, 1, m->dxt,
                           m->fix_dyn ? NULL : m->dyn_gth, m->kscr);
    if (!m->fix_dyn)
      for (i = 0; i < dk[a].n_params; ++i) gth[(size_t)a * m->n_dyn_params + i] += m->dyn_gth[i];
    for (r = 0; r < na; ++r) {
      double *g0 = gx + (size_t)m->pair_in[off + r] * q, *g1 = g0 + q;
      for (c = 0; c < q; ++c) {
        double gz = w * m->za[(size_t)r * q + c];
        g0[c] += m->dxt[(size_t)c * na + r] - (m->diff ? gz : 0.0);
        g1[c] += gz;
      }
    }
  }
  for (s = 0; s < m->n_seq && m->first_prior; ++s) { /* Gaussian prior on each first frame */
    const double *x1 = x + (size_t)m->seq_start[s] * q;
    for (c = 0; c < q; ++c) {
      val += 0.5 * x1[c] * x1[c];
      if (gx) gx[(size_t)m->seq_start[s] * q + c] += x1[c];
    }
    if (m->constants) val += 0.5 * q * LN2PI;
  }
  *f += val;
  return TPLVM_OK;
}

/* Activity a's term in its sparse form on its inducing inputs z, its na pairs gathered in
   m->zin, zout, zt: adds w times it to *f; with gx, its gradient in the latent points to gx,
   in the hyperparameters to m->dyn_gth (written), in z to gz. */
static tplvm_result tplvm__dyn_sparse(tplvm_gplvm *m, int a, int na, const double *z,
                                      const tplvm_kernel *dk, double *f, double *gx, double *gz) {
  int off = m->act_off[a], q = m->q, r, c;
  double tv, w = m->dyn_w;
  tplvm__sgp sg;
  tplvm_result res;
  tplvm__sgp_dyn(m, na, m->dz_m[a], z, &sg);
  if ((res = tplvm__sparse_core(m, &sg, &dk[a], &m->spw, &tv)) < 0) return res;
  *f += w * tv; /* Eq. 2's activity term, weighted by D/Q when balanced */
  if (!gx) return TPLVM_OK;
  memset(m->dxt, 0, (size_t)q * na * sizeof(double));
  memset(m->dyn_gth, 0, sizeof m->dyn_gth);
  tplvm__sparse_grad(m, &sg, &m->spw, w, m->dxt, gz, m->za, m->dyn_gth);
  for (r = 0; r < na; ++r) { /* inputs x_t, outputs x_t+1 (or x_t+1 - x_t) */
    double *g0 = gx + (size_t)m->pair_in[off + r] * q, *g1 = g0 + q;
    for (c = 0; c < q; ++c) {
      double gzo = m->za[(size_t)r * q + c];
      g0[c] += m->dxt[(size_t)c * na + r] - (m->diff ? gzo : 0.0);
      g1[c] += gzo;
    }
  }
  return TPLVM_OK;
}

/* Factor K at the lower triangle held in src (n x n, ld n) into dst with escalating jitter;
   returns the jitter used, or -1 when even the largest fails. */
static double tplvm__chol_escalate(const tplvm__la *la, int n, const double *src, double *dst) {
  double md = 0.0, jitter = 0.0;
  int i, t;
  for (i = 0; i < n; ++i) md += src[(size_t)i * n + i];
  md = md > 0.0 ? md / n : 1.0;
  for (t = 0; t < 8; ++t) {
    for (i = 0; i < n; ++i) {
      memcpy(dst + (size_t)i * n, src + (size_t)i * n, ((size_t)i + 1) * sizeof(double));
      dst[(size_t)i * n + i] += jitter;
    }
    if (!tplvm__la_chol(la, n, dst, (size_t)n)) return jitter;
    jitter = jitter == 0.0 ? 1e-10 * md : jitter * 10.0;
  }
  return -1.0;
}

/* Rows of L^-1 for the n x n lower factor l, packed (row i holds i + 1 entries). */
static void tplvm__tri_inverse_packed(int n, const double *l, double *out) {
  int i, j, k;
  for (i = 0; i < n; ++i) {
    double *ri = out + (size_t)i * (i + 1) / 2;
    const double *lrow = l + (size_t)i * n;
    for (j = 0; j <= i; ++j) { /* (L^-1)_ij = (delta_ij - sum_{j<=k<i} L_ik (L^-1)_kj) / L_ii */
      double sacc = i == j ? 1.0 : 0.0;
      for (k = j; k < i; ++k) sacc -= lrow[k] * out[(size_t)k * (k + 1) / 2 + j];
      ri[j] = sacc / lrow[i];
    }
  }
}

/* Predictive variance at x of a GP on the s inputs xst (q x s) whose factor's inverse rows are
   packed in linv: k(x,x) - |L^-1 k*|^2 (white noise included). scr: kernel row scratch. */
static double tplvm__sod_var(const tplvm_kernel *k, const tplvm__kplan *p, int q, const double *x,
                             const double *xst, int s, const double *linv, double *scr) {
  tplvm__krow row;
  const double *ks;
  double s2;
  int j;
  tplvm__kernel_diag(k, p, 1, q, x, (size_t)q, 1, &s2);
  if (s == 0) return s2 > 1e-300 ? s2 : 1e-300;
  tplvm__krow_init(k, s, scr, &row);
  row.m = s;
  row.diag = -1;
  tplvm__kernel_row(k, p, q, x, 1, xst, (size_t)s, &row);
  ks = tplvm__krow_root(k, &row);
  for (j = 0; j < s; ++j) {
    double v = tplvm__dot(j + 1, linv + (size_t)j * (j + 1) / 2, ks);
    s2 -= v * v;
  }
  return s2 > 1e-300 ? s2 : 1e-300;
}

/* Log mixture weights -Q/2 ln(2 pi s_a^2), normalised in place to weights summing to one. */
static void tplvm__normalise_log_weights(int n_act, double *w) {
  double lmax = -HUGE_VAL, tot = 0.0;
  int a;
  for (a = 0; a < n_act; ++a)
    if (w[a] > lmax) lmax = w[a];
  for (a = 0; a < n_act; ++a) tot += (w[a] = exp(w[a] - lmax));
  for (a = 0; a < n_act; ++a) w[a] /= tot;
}

/* Activity a's posterior: its basis count *nb (pairs, or inducing inputs), the factor of K_a
   (or of its K_uu) in dpost_l, and *l2 the sparse form's L_A after it (NULL when exact). */
static const double *tplvm__dyn_fac(const tplvm_gplvm *m, int a, int *nb, const double **l2) {
  size_t loff = 0, b;
  int i;
  for (i = 0; i < a; ++i) {
    b = (size_t)(m->db_off[i + 1] - m->db_off[i]);
    loff += (m->dz_m[i] ? 2u : 1u) * b * b;
  }
  *nb = m->db_off[a + 1] - m->db_off[a];
  *l2 = m->dz_m[a] ? m->dpost_l + loff + (size_t)*nb * *nb : NULL;
  return m->dpost_l + loff;
}

/* Dynamics posterior at latent x (inducing inputs at p, or the model's when p is NULL): per
   activity its basis (pair inputs, or inducing inputs) transposed in dpost_xt, the factor of
   K_a (packed in dpost_l; with the sparse form L_uu then L_A) and the weights in dpost_a
   (K_a^-1 Z_a, or beta), and the mixture subset of its basis. */
static tplvm_result tplvm__dyn_posterior(tplvm_gplvm *m, const double *x, const double *p,
                                         const tplvm_kernel *dk) {
  int a, q = m->q;
  for (a = 0; a < m->n_act; ++a) {
    tplvm__kplan plan;
    int na = tplvm__dyn_gather(m, a, x, m->zin, m->zout, m->zt), nb, k, c;
    const double *l2;
    double *l = (double *)(void *)tplvm__dyn_fac(m, a, &nb, &l2),
           *za = m->dpost_a + (size_t)m->db_off[a] * q,
           *bt = m->dpost_xt + (size_t)m->db_off[a] * q,
           *mx = m->mix_xt + (size_t)a * TPLVM__MIX_MAX * q;
    int sn = nb < TPLVM__MIX_MAX ? nb : TPLVM__MIX_MAX;
    if (!na) continue;
    tplvm__kernel_plan(&dk[a], &plan);
    if (m->dz_m[a]) {
      tplvm__sgp sg;
      double v;
      const double *z = p ? tplvm__dzp(m, p, a) : m->dz + (size_t)m->dz_off[a] * q;
      tplvm__sgp_dyn(m, na, nb, z, &sg);
      if (tplvm__sparse_core(m, &sg, &dk[a], &m->spw, &v) < 0)
        return TPLVM__FAIL(&m->ctx, TPLVM_ERR_NOT_PD, "gpdm: sparse dynamics not PD");
      tplvm__sparse_keep(m, &sg, &m->spw, l, (double *)(void *)l2, za);
      tplvm__transpose(nb, q, z, (size_t)q, bt, (size_t)nb);
    } else {
      tplvm__kernel_sym(&dk[a], &plan, na, q, m->zt, m->kx, (size_t)na, 0, m->kscr);
      if (tplvm__chol_escalate(&m->la, na, m->kx, l) < 0.0)
        return TPLVM__FAIL(&m->ctx, TPLVM_ERR_NOT_PD, "gpdm: dynamics kernel not PD");
      memcpy(bt, m->zt, (size_t)na * q * sizeof(double));
      memcpy(za, m->zout, (size_t)na * q * sizeof(double));
      tplvm__la_trsm(&m->la, 0, na, q, l, (size_t)na, za, (size_t)q);
      tplvm__la_trsm(&m->la, 1, na, q, l, (size_t)na, za, (size_t)q);
    }
    /* the subset for the mixture weights: S evenly spaced points of the basis */
    for (k = 0; k < sn; ++k)
      for (c = 0; c < q; ++c) mx[(size_t)c * sn + k] = bt[(size_t)c * nb + (size_t)k * nb / sn];
    tplvm__kernel_sym(&dk[a], &plan, sn, q, mx, m->kx, (size_t)sn, 0, m->kscr);
    if (tplvm__chol_escalate(&m->la, sn, m->kx, m->mix_tmp) < 0.0)
      return TPLVM__FAIL(&m->ctx, TPLVM_ERR_NOT_PD, "gpdm: mixture subset not PD");
    tplvm__tri_inverse_packed(sn, m->mix_tmp, m->mix_linv + (size_t)a * TPLVM__MIX_PACKED);
    m->mix_n[a] = sn;
  }
  return TPLVM_OK;
}

static tplvm_result tplvm__ll_validate(const tplvm_context *ctx, const tplvm_gplvm_desc *desc) {
  int c, i, t, any = 0;
  if (!desc->ll_nbr && !desc->ll_w) return TPLVM_OK;
  if (!desc->ll_nbr || !desc->ll_w)
    return TPLVM__FAIL(ctx, TPLVM_ERR_NULL_ARGUMENT, "ll prior: need both ll_nbr and ll_w");
  if (desc->ll_k < 1 || desc->ll_k >= desc->n)
    return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_NEIGHBOURS, "ll prior: need 1 <= ll_k < n");
  if (!(desc->ll_sigma2 > 0.0) || desc->ll_sigma2 > DBL_MAX)
    return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_VARIANCE, "ll prior: ll_sigma2 must be > 0");
  for (c = 0; c < desc->q; ++c) {
    if (!desc->ll_nbr[c] != !desc->ll_w[c])
      return TPLVM__FAIL(ctx, TPLVM_ERR_NULL_ARGUMENT, "ll prior: dimension without weights");
    if (!desc->ll_nbr[c]) continue;
    any = 1;
    for (i = 0; i < desc->n * desc->ll_k; ++i) {
      t = desc->ll_nbr[c][i];
      if (t < 0 || t >= desc->n || t == i / desc->ll_k)
        return TPLVM__FAILI(ctx, TPLVM_ERR_INVALID_NEIGHBOURS, "ll prior: ll_nbr of dimension", c);
    }
    if (!tplvm__all_finite(desc->ll_w[c], (size_t)desc->n * desc->ll_k))
      return TPLVM__FAILI(ctx, TPLVM_ERR_NOT_FINITE, "ll prior: ll_w of dimension", c);
  }
  return any ? TPLVM_OK
             : TPLVM__FAIL(ctx, TPLVM_ERR_NO_DIMENSION, "ll prior: ll_nbr marks no dimension");
}

/* Copies of the prior's weights (one allocation for the neighbour table). */
static tplvm_result tplvm__ll_setup(tplvm_gplvm *m, const tplvm_gplvm_desc *desc) {
  size_t nk = (size_t)m->n * desc->ll_k;
  int c;
  m->ll_nbr = (int *)tplvm__alloc(&m->ctx, (size_t)m->q * nk * sizeof(int));
  if (!m->ll_nbr) return TPLVM__FAIL(&m->ctx, TPLVM_ERR_OUT_OF_MEMORY, "ll prior: tables");
  m->ll_k = desc->ll_k;
  m->ll_inv_s2 = 1.0 / desc->ll_sigma2;
  for (c = 0; c < m->q; ++c) {
    m->ll_on[c] = desc->ll_nbr[c] != NULL;
    if (!m->ll_on[c]) continue;
    memcpy(m->ll_nbr + c * nk, desc->ll_nbr[c], nk * sizeof(int));
    memcpy(m->ll_w + c * nk, desc->ll_w[c], nk * sizeof(double));
  }
  return TPLVM_OK;
}

/* Eq. 5's prior: adds (1/s2) sum_c |x_c - W_c x_c|^2 to *f and its gradient to g (n x q). */
static void tplvm__ll_objective(const tplvm_gplvm *m, const double *x, double *f, double *g) {
  int c, i, a, n = m->n, q = m->q, k = m->ll_k;
  size_t nk = (size_t)n * k;
  double val = 0.0;
  for (c = 0; c < q; ++c) {
    const int *nb = m->ll_nbr + c * nk;
    const double *w = m->ll_w + c * nk;
    if (!m->ll_on[c]) continue;
    for (i = 0; i < n; ++i) { /* r_i = x_ic - sum_j w_ij x_jc */
      double rec = 0.0;
      for (a = 0; a < k; ++a)
        rec += w[(size_t)i * k + a] * x[(size_t)nb[(size_t)i * k + a] * q + c];
      m->ll_r[i] = x[(size_t)i * q + c] - rec;
      val += m->ll_r[i] * m->ll_r[i];
    }
    if (!g) continue;
    for (i = 0; i < n; ++i) { /* d/dx = 2/s2 (r - W^T r) */
      double gi = 2.0 * m->ll_inv_s2 * m->ll_r[i];
      g[(size_t)i * q + c] += gi;
      for (a = 0; a < k; ++a) g[(size_t)nb[(size_t)i * k + a] * q + c] -= gi * w[(size_t)i * k + a];
    }
  }
  *f += m->ll_inv_s2 * val;
}

/* ---- back-constraints (Eq. 3) ---- */

/* Latent positions from the packed latent block u (n x q) and the biases: free columns as
   they are, back-constrained ones x_c = K_c a_c + a_c0. */
static void tplvm__bc_latent(const tplvm_gplvm *m, const double *u, const double *bias, double *x) {
  int c, i, j, n = m->n, q = m->q;
  for (c = 0; c < q; ++c) {
    int sl = m->bc_slot[c];
    if (sl < 0) {
      for (i = 0; i < n; ++i) x[(size_t)i * q + c] = u[(size_t)i * q + c];
      continue;
    }
    for (i = 0; i < n; ++i) { /* x_ic = sum_m<s K_c[i][m] a_mc + a_c0 */
      const double *ki = m->bc_k + ((size_t)sl * n + i) * m->bc_s;
      double sacc = bias[sl];
      for (j = 0; j < m->bc_s; ++j) sacc += ki[j] * u[(size_t)j * q + c];
      x[(size_t)i * q + c] = sacc;
    }
  }
}

/* Kernel matrices of the dimensions back-constrained by the learnt phase ph (n): the RBF on
   cos or sin of the phase, into their bc_k slots. */
static void tplvm__ph_kernels(tplvm_gplvm *m, const double *ph) {
  int c, i, j, n = m->n;
  for (c = 0; c < m->q; ++c) {
    double *kc;
    if (!m->bc_phase[c]) continue;
    kc = m->bc_k + (size_t)m->bc_slot[c] * n * n;
    for (i = 0; i < n; ++i) {
      double fi = m->bc_phase[c] == TPLVM_PHASE_COS ? cos(ph[i]) : sin(ph[i]);
      kc[(size_t)i * n + i] = 1.0;
      for (j = 0; j < i; ++j) {
        double fj = m->bc_phase[c] == TPLVM_PHASE_COS ? cos(ph[j]) : sin(ph[j]), e = fi - fj;
        kc[(size_t)i * n + j] = kc[(size_t)j * n + i] = exp(-0.5 * m->ph_gamma * e * e);
      }
    }
  }
}

/* dL/dphi into gph (n) from dL/dX in g (latent block) at packed p, the kernels being those
   of p's phase: with f = cos or sin of phi and K_pm = exp(-gamma/2 (f_p - f_m)^2),
   dL/df_p = -gamma [G_p sum_m a_m (f_p - f_m) K_pm + a_p sum_i G_i (f_p - f_i) K_pi]. */
static void tplvm__ph_grad(const tplvm_gplvm *m, const double *p, const double *g, double *gph) {
  int c, i, j, n = m->n, q = m->q;
  const double *ph = p + (size_t)tplvm_gplvm_num_params(m) - m->n_ph;
  for (i = 0; i < n; ++i) gph[i] = 0.0;
  for (c = 0; c < q; ++c) {
    const double *kc;
    int cs;
    if (!m->bc_phase[c]) continue;
    kc = m->bc_k + (size_t)m->bc_slot[c] * n * n;
    cs = m->bc_phase[c] == TPLVM_PHASE_COS;
    for (i = 0; i < n; ++i) {
      double fi = cs ? cos(ph[i]) : sin(ph[i]), dfi = cs ? -sin(ph[i]) : cos(ph[i]), s1 = 0.0,
             s2 = 0.0;
      for (j = 0; j < n; ++j) {
        double fj = cs ? cos(ph[j]) : sin(ph[j]), kij = kc[(size_t)i * n + j] * (fi - fj);
        s1 += p[(size_t)j * q + c] * kij;
        s2 += g[(size_t)j * q + c] * kij;
      }
      gph[i] += -m->ph_gamma * (g[(size_t)i * q + c] * s1 + p[(size_t)i * q + c] * s2) * dfi;
    }
  }
}

/* Chain rule in place: g (latent block, n x q) holds dL/dX; back-constrained columns become
   dL/da_c = K_c^T dL/dx_c (= K_c dL/dx_c for a symmetric square K_c; rows past bc_s of a
   rectangular one are unused, gradient 0), gb[slot] = dL/da_c0 = sum_i dL/dx_ic. */
static void tplvm__bc_chain(const tplvm_gplvm *m, double *g, double *gb, double *tmp) {
  int c, i, j, n = m->n, q = m->q, s = m->bc_s;
  for (c = 0; c < q; ++c) {
    int sl = m->bc_slot[c];
    double sb = 0.0;
    if (sl < 0) continue;
    for (i = 0; i < n; ++i) {
      tmp[i] = g[(size_t)i * q + c];
      sb += tmp[i];
    }
    if (s == n) {
      for (i = 0; i < n; ++i)
        g[(size_t)i * q + c] = tplvm__dot(n, m->bc_k + ((size_t)sl * n + i) * n, tmp);
    } else {
      for (j = 0; j < n; ++j) g[(size_t)j * q + c] = 0.0;
      for (i = 0; i < n; ++i) {
        const double *ki = m->bc_k + ((size_t)sl * n + i) * s;
        for (j = 0; j < s; ++j) g[(size_t)j * q + c] += ki[j] * tmp[i];
      }
    }
    gb[sl] = sb;
  }
}

/* A rectangular K_c's start (n x s, s < n): the ridge least squares (K^T K + eps I) a =
   K^T (x_c - a_c0), eps = 1e-2 mean diag of K^T K; the unused rows of a are 0. */
static tplvm_result tplvm__bc_init_rect(tplvm_gplvm *m, int c, int sl, double mu) {
  int i, j, k, n = m->n, q = m->q, s = m->bc_s;
  const double *kc = m->bc_k + (size_t)sl * n * s;
  double md = 0.0;
  for (j = 0; j < s; ++j) /* lower triangle of K^T K */
    for (k = 0; k <= j; ++k) {
      double acc = 0.0;
      for (i = 0; i < n; ++i) acc += kc[(size_t)i * s + j] * kc[(size_t)i * s + k];
      m->w[(size_t)j * s + k] = acc;
    }
  for (j = 0; j < s; ++j) md += m->w[(size_t)j * s + j];
  md = md > 0.0 ? md / s : 1.0;
  for (j = 0; j < s; ++j) m->w[(size_t)j * s + j] += 1e-2 * md;
  if (tplvm__chol_escalate(&m->la, s, m->w, m->post_l) < 0.0)
    return TPLVM__FAIL(&m->ctx, TPLVM_ERR_NOT_PD, "bc: K^T K of a rectangular matrix not PD");
  for (j = 0; j < s; ++j) {
    double acc = 0.0;
    for (i = 0; i < n; ++i) acc += kc[(size_t)i * s + j] * (m->x[(size_t)i * q + c] - mu);
    m->alpha[j] = acc;
  }
  tplvm__la_trsm(&m->la, 0, s, 1, m->post_l, (size_t)s, m->alpha, 1);
  tplvm__la_trsm(&m->la, 1, s, 1, m->post_l, (size_t)s, m->alpha, 1);
  for (i = 0; i < n; ++i) m->u[(size_t)i * q + c] = i < s ? m->alpha[i] : 0.0;
  return TPLVM_OK;
}

/* Starting constraints: a_c0 the column mean and a_c the least-squares fit
   (K_c + eps I) a_c = x_c - a_c0 to the starting latent column (ridge eps = 1e-2 mean
   diag, so that a stays moderate when K_c is nearly singular); rectangular K_c: above. */
static tplvm_result tplvm__bc_init(tplvm_gplvm *m) {
  int c, i, n = m->n, q = m->q;
  double *bias = m->u + (size_t)n * q;
  tplvm_result r;
  for (c = 0; c < q; ++c) {
    int sl = m->bc_slot[c];
    double mu = 0.0, md = 0.0;
    for (i = 0; i < n; ++i) m->u[(size_t)i * q + c] = m->x[(size_t)i * q + c];
    if (sl < 0) continue;
    if (m->bc_s < n) {
      for (i = 0; i < n; ++i) mu += m->x[(size_t)i * q + c];
      bias[sl] = mu /= n;
      if ((r = tplvm__bc_init_rect(m, c, sl, mu)) < 0) return r;
      continue;
    }
    for (i = 0; i < n; ++i) {
      mu += m->x[(size_t)i * q + c];
      md += m->bc_k[((size_t)sl * n + i) * n + i];
    }
    mu /= n;
    md = md > 0.0 ? md / n : 1.0;
    bias[sl] = mu;
    for (i = 0; i < n; ++i) { /* lower triangle of K_c + eps I into w, factor with jitter */
      memcpy(m->w + (size_t)i * n, m->bc_k + ((size_t)sl * n + i) * n,
             ((size_t)i + 1) * sizeof(double));
      m->w[(size_t)i * n + i] += 1e-2 * md;
    }
    if (tplvm__chol_escalate(&m->la, n, m->w, m->post_l) < 0.0)
      return TPLVM__FAIL(&m->ctx, TPLVM_ERR_NOT_PD, "bc: kernel matrix not PD");
    for (i = 0; i < n; ++i) m->alpha[i] = m->x[(size_t)i * q + c] - mu;
    tplvm__la_trsm(&m->la, 0, n, 1, m->post_l, (size_t)n, m->alpha, 1);
    tplvm__la_trsm(&m->la, 1, n, 1, m->post_l, (size_t)n, m->alpha, 1);
    for (i = 0; i < n; ++i) m->u[(size_t)i * q + c] = m->alpha[i];
  }
  tplvm__bc_latent(m, m->u, bias, m->x); /* the fitted columns replace the start */
  return TPLVM_OK;
}

static tplvm_result tplvm__dyn_validate(const tplvm_context *ctx, const tplvm_gplvm_desc *desc) {
  const tplvm_dynamics_desc *dd = &desc->dynamics;
  int s, total = 0, na = dd->n_activities ? dd->n_activities : 1;
  tplvm_result r;
  if (dd->n_sequences == 0) return TPLVM_OK;
  if (dd->n_sequences < 0 || !dd->seq_length)
    return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_SEQUENCE, "gpdm: sequences");
  if (na < 1 || na > TPLVM_MAX_ACTIVITIES)
    return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_ACTIVITY, "gpdm: n_activities out of range");
  for (s = 0; s < dd->n_sequences; ++s) {
    if (dd->seq_length[s] < 2 || dd->seq_length[s] > desc->n - total)
      return TPLVM__FAILI(ctx, TPLVM_ERR_INVALID_SEQUENCE, "gpdm: seq_length of sequence", s);
    total += dd->seq_length[s];
    if (dd->seq_activity && (dd->seq_activity[s] < 0 || dd->seq_activity[s] >= na))
      return TPLVM__FAILI(ctx, TPLVM_ERR_INVALID_ACTIVITY, "gpdm: seq_activity of sequence", s);
  }
  if (total != desc->n)
    return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_SEQUENCE, "gpdm: lengths do not sum to n");
  if (!tplvm__flag_ok(dd->differences))
    return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_FLAG, "gpdm: differences");
  if (!tplvm__flag_ok(dd->fix_hyperparameters))
    return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_FLAG, "gpdm: fix_hyperparameters");
  if (!tplvm__flag_ok(dd->balanced))
    return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_FLAG, "gpdm: balanced");
  if (!tplvm__flag_ok(dd->no_first_prior))
    return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_FLAG, "gpdm: no_first_prior");
  if (dd->noise_floor != dd->noise_floor || fabs(dd->noise_floor) > DBL_MAX)
    return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_FLOOR, "gpdm: noise_floor not finite");
  if (dd->kernel && (r = tplvm_kernel_validate(dd->kernel)) < 0)
    return TPLVM__FAIL(ctx, r, "gpdm: invalid dynamics kernel");
  if (dd->kernel && !tplvm__kernel_dims_ok(dd->kernel, desc->q))
    return TPLVM__FAIL(ctx, TPLVM_ERR_KERNEL_DIMS, "gpdm: dynamics kernel's RBF_ARD dims != q");
  return TPLVM_OK;
}

/* Sequence and pair tables of a validated dynamics description, and the dynamics kernels. */
static tplvm_result tplvm__dyn_setup(tplvm_gplvm *m, const tplvm_gplvm_desc *desc) {
  const tplvm_dynamics_desc *dd = &desc->dynamics;
  int s, a, t, start = 0, np = 0;
  m->n_seq = dd->n_sequences;
  m->n_act = dd->n_activities ? dd->n_activities : 1;
  m->diff = dd->differences;
  m->fix_dyn = dd->fix_hyperparameters;
  m->dyn_w = dd->balanced ? (double)m->d / m->q : 1.0;
  m->dyn_floor = dd->noise_floor == 0.0 ? 1e-3 : dd->noise_floor > 0.0 ? dd->noise_floor : 0.0;
  m->first_prior = !dd->no_first_prior;
  m->ib = (int *)tplvm__alloc(&m->ctx, (3u * (size_t)m->n_seq + (size_t)m->n) * sizeof(int));
  if (!m->ib) return TPLVM__FAIL(&m->ctx, TPLVM_ERR_OUT_OF_MEMORY, "gpdm: tables");
  m->seq_start = m->ib;
  m->seq_len = m->seq_start + m->n_seq;
  m->seq_act = m->seq_len + m->n_seq;
  m->pair_in = m->seq_act + m->n_seq;
  for (s = 0; s < m->n_seq; ++s) {
    m->seq_start[s] = start;
    m->seq_len[s] = dd->seq_length[s];
    m->seq_act[s] = dd->seq_activity ? dd->seq_activity[s] : 0;
    start += dd->seq_length[s];
  }
  for (a = 0; a < m->n_act; ++a) { /* pairs grouped by activity, in frame order */
    m->act_off[a] = np;
    for (s = 0; s < m->n_seq; ++s)
      if (m->seq_act[s] == a)
        for (t = 0; t + 1 < m->seq_len[s]; ++t) m->pair_in[np++] = m->seq_start[s] + t;
  }
  m->act_off[m->n_act] = np;
  for (a = 0; a < m->n_act; ++a) {
    if (dd->kernel) {
      m->dkern[a] = *dd->kernel;
    } else { /* Wang et al.: RBF + linear + white on the latent positions */
      int r0 = 0, l0 = 1, s0 = 2, w0 = 3; /* the indices the four adds return */
      tplvm_kernel_init(&m->dkern[a]);
      tplvm_kernel_add_rbf(&m->dkern[a], 1.0, 1.0, &r0);
      tplvm_kernel_add_linear(&m->dkern[a], 1.0, &l0);
      tplvm_kernel_add_sum(&m->dkern[a], r0, l0, &s0);
      tplvm_kernel_add_white(&m->dkern[a], 100.0, &w0);
      tplvm_kernel_add_sum(&m->dkern[a], s0, w0, NULL);
    }
  }
  m->n_dyn_params = m->dkern[0].n_params;
  return TPLVM_OK;
}

/* Posterior at latent x with pose kernel k (and dynamics kernels dk): K(X,X) into w, its
   factor with escalating jitter into post_l, post_alpha = K^-1 Y; then the dynamics. */
static tplvm_result tplvm__gplvm_posterior(tplvm_gplvm *m, const double *x, const double *p,
                                           const tplvm_kernel *k, const tplvm_kernel *dk) {
  int n = m->n;
  tplvm__kplan plan;
  double jitter;
  tplvm__kernel_plan(k, &plan);
  tplvm__transpose(n, m->q, x, (size_t)m->q, m->xt, (size_t)n);
  if (m->sp_m) { /* the sparse form: L_uu, L_A and beta on the inducing inputs */
    tplvm__sgp sg;
    double v;
    const double *z = p ? tplvm__zp(m, p) : m->z;
    tplvm__sgp_pose(m, x, z, &sg);
    if (tplvm__sparse_core(m, &sg, k, &m->spw, &v) < 0)
      return TPLVM__FAIL(&m->ctx, TPLVM_ERR_NOT_PD, "gplvm: sparse posterior not PD");
    tplvm__sparse_keep(m, &sg, &m->spw, m->post_l, m->post_la, m->post_alpha);
    tplvm__transpose(m->sp_m, m->q, z, (size_t)m->q, m->post_xt, (size_t)m->sp_m);
    m->post_jitter = sg.eps;
    m->pb_n = m->sp_m;
    return m->n_act ? tplvm__dyn_posterior(m, x, p, dk) : TPLVM_OK;
  }
  tplvm__kernel_sym(k, &plan, n, m->q, m->xt, m->w, (size_t)n, 0, m->kscr);
  jitter = tplvm__chol_escalate(&m->la, n, m->w, m->post_l);
  if (jitter < 0.0) return TPLVM__FAIL(&m->ctx, TPLVM_ERR_NOT_PD, "gplvm: posterior K not PD");
  m->post_jitter = jitter;
  m->pb_n = n;
  memcpy(m->post_xt, m->xt, (size_t)n * m->q * sizeof(double));
  memcpy(m->post_alpha, m->y, (size_t)n * m->d * sizeof(double));
  tplvm__la_trsm(&m->la, 0, n, m->d, m->post_l, (size_t)n, m->post_alpha, (size_t)m->d);
  tplvm__la_trsm(&m->la, 1, n, m->d, m->post_l, (size_t)n, m->post_alpha, (size_t)m->d);
  return m->n_act ? tplvm__dyn_posterior(m, x, p, dk) : TPLVM_OK;
}

/* ---- creating a model: validate the description, lay out one block, normalise, start ---- */

/* The counts a validated description fixes the workspace by. */
typedef struct tplvm__gshape {
  size_t n, d, q, nbc, nph, ll_k, nact; /* nbc: back-constrained dimensions; nph: n or 0 */
  int dyn;
  size_t sp_m, sp_dm; /* inducing inputs of the pose GP, of each activity (0: exact) */
  size_t bc_s;        /* columns of the back-constraint matrices (n when square) */
} tplvm__gshape;

/* The sparse description: its fields, and the kernels' form (a white-free part + WHITE). */
static tplvm_result tplvm__sparse_validate(const tplvm_context *ctx, const tplvm_gplvm_desc *desc,
                                           tplvm__gshape *s) {
  const tplvm_sparse_desc *sd = &desc->sparse;
  tplvm_kernel kf;
  int map[TPLVM_KERNEL_MAX_PARAMS], wp;
  s->sp_m = s->sp_dm = 0;
  if ((int)sd->type < 0 || sd->type >= TPLVM_SPARSE_TYPE_COUNT)
    return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_ENUM, "sparse: type");
  if (!tplvm__flag_ok(sd->fix_inducing))
    return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_FLAG, "sparse: fix_inducing");
  if (sd->jitter != sd->jitter || fabs(sd->jitter) > DBL_MAX)
    return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_JITTER, "sparse: jitter");
  if (sd->type == TPLVM_SPARSE_NONE) {
    if (sd->m || sd->dyn_m || sd->z || sd->fix_inducing || sd->jitter != 0.0)
      return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_INDUCING, "sparse: fields set without a type");
    return TPLVM_OK;
  }
  if (sd->m < 0 || sd->m > desc->n)
    return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_INDUCING, "sparse: m must be in [0, n]");
  if (sd->dyn_m < 0 || sd->dyn_m > desc->n)
    return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_INDUCING, "sparse: dyn_m must be in [0, n]");
  if (!sd->m && !sd->dyn_m)
    return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_INDUCING, "sparse: neither m nor dyn_m");
  if (sd->dyn_m && desc->dynamics.n_sequences <= 0)
    return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_INDUCING, "sparse: dyn_m without dynamics");
  if (sd->z && !sd->m) return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_INDUCING, "sparse: z without m");
  if (sd->z && !tplvm__all_finite(sd->z, (size_t)sd->m * desc->q))
    return TPLVM__FAIL(ctx, TPLVM_ERR_NOT_FINITE, "sparse: z");
  if (sd->m && desc->kernel && tplvm__kernel_split_white(desc->kernel, &kf, map, &wp) < 0)
    return TPLVM__FAIL(ctx, TPLVM_ERR_SPARSE_KERNEL, "sparse: pose kernel");
  if (sd->dyn_m && desc->dynamics.kernel &&
      tplvm__kernel_split_white(desc->dynamics.kernel, &kf, map, &wp) < 0)
    return TPLVM__FAIL(ctx, TPLVM_ERR_SPARSE_KERNEL, "sparse: dynamics kernel");
  s->sp_m = (size_t)sd->m;
  s->sp_dm = (size_t)sd->dyn_m;
  return TPLVM_OK;
}

/* The sparse parts of a model after its dynamics tables: counts and offsets of the inducing
   inputs, and each activity's posterior basis (its pairs, or its inducing inputs). */
static void tplvm__sparse_setup(tplvm_gplvm *m, const tplvm_gplvm_desc *desc) {
  const tplvm_sparse_desc *sd = &desc->sparse;
  int a;
  m->sp_type = sd->type;
  m->sp_fix = sd->fix_inducing;
  m->sp_m = sd->m;
  m->sp_jit = sd->jitter == 0.0 ? 1e-6 : sd->jitter > 0.0 ? sd->jitter : 0.0;
  m->dz_off[0] = m->db_off[0] = 0;
  for (a = 0; a < m->n_act; ++a) {
    int na = m->act_off[a + 1] - m->act_off[a];
    m->dz_m[a] = sd->dyn_m < na ? sd->dyn_m : na;
    m->dz_off[a + 1] = m->dz_off[a] + m->dz_m[a];
    m->db_off[a + 1] = m->db_off[a] + (m->dz_m[a] ? m->dz_m[a] : na);
  }
}

/* Starting inducing inputs: given, or latent points evenly spaced in row order (the pose GP)
   and pair inputs evenly spaced among each activity's pairs. */
static void tplvm__sparse_start(tplvm_gplvm *m, const tplvm_gplvm_desc *desc) {
  int k, a, q = m->q;
  if (desc->sparse.z)
    memcpy(m->z, desc->sparse.z, (size_t)m->sp_m * q * sizeof(double));
  else
    for (k = 0; k < m->sp_m; ++k)
      memcpy(m->z + (size_t)k * q, m->x + (size_t)k * m->n / m->sp_m * q,
             (size_t)q * sizeof(double));
  for (a = 0; a < m->n_act; ++a) {
    int na = m->act_off[a + 1] - m->act_off[a], ma = m->dz_m[a];
    for (k = 0; k < ma; ++k)
      memcpy(m->dz + ((size_t)m->dz_off[a] + k) * q,
             m->x + (size_t)m->pair_in[m->act_off[a] + (size_t)k * na / ma] * q,
             (size_t)q * sizeof(double));
  }
}

/* Back-constraint kernels given as matrices: finite and symmetric; counts them into *nbc. */
static tplvm_result tplvm__bc_validate(const tplvm_context *ctx, const tplvm_gplvm_desc *desc,
                                       size_t *nbc, size_t *nph) {
  size_t n = (size_t)desc->n, a, b, sc = desc->bc_cols > 0 ? (size_t)desc->bc_cols : n;
  int i;
  *nbc = *nph = 0;
  if (desc->bc_cols < 0 || desc->bc_cols > desc->n || (desc->bc_cols && !desc->bc_k) ||
      (desc->bc_cols && desc->bc_cols < desc->n && desc->bc_phase))
    return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_BC_COLS, "bc: bc_cols");
  if (desc->bc_k) {
    for (i = 0; i < desc->q; ++i) {
      const double *kc = desc->bc_k[i];
      double big = 0.0;
      if (!kc) continue;
      if (!tplvm__all_finite(kc, n * sc))
        return TPLVM__FAILI(ctx, TPLVM_ERR_NOT_FINITE, "bc: bc_k of dimension", i);
      for (a = 0; a < n * sc; ++a) big = fabs(kc[a]) > big ? fabs(kc[a]) : big;
      for (a = 0; a < n && sc == n; ++a) /* a square matrix must be symmetric */
        for (b = 0; b < a; ++b)
          if (fabs(kc[a * n + b] - kc[b * n + a]) > 1e-12 * big)
            return TPLVM__FAILI(ctx, TPLVM_ERR_NOT_SYMMETRIC,
                                "bc: kernel matrix not symmetric, dimension", i);
      ++*nbc;
    }
    if (!*nbc && !desc->bc_phase)
      return TPLVM__FAIL(ctx, TPLVM_ERR_NO_DIMENSION, "bc: bc_k marks no dimension");
  }
  if (!desc->bc_phase) return TPLVM_OK;
  for (i = 0; i < desc->q; ++i) {
    if (desc->bc_phase[i] < TPLVM_PHASE_NONE || desc->bc_phase[i] > TPLVM_PHASE_SIN)
      return TPLVM__FAILI(ctx, TPLVM_ERR_INVALID_ENUM, "bc: bc_phase of dimension", i);
    if (desc->bc_phase[i] && desc->bc_k && desc->bc_k[i])
      return TPLVM__FAILI(ctx, TPLVM_ERR_PHASE_WITH_MATRIX, "bc: bc_phase and bc_k of dimension",
                          i);
    if (desc->bc_phase[i]) {
      ++*nbc;
      *nph = n;
    }
  }
  if (!*nph) return TPLVM__FAIL(ctx, TPLVM_ERR_NO_DIMENSION, "bc: bc_phase marks no dimension");
  if (!desc->phase) return TPLVM__FAIL(ctx, TPLVM_ERR_NULL_ARGUMENT, "bc: phase");
  if (desc->n_phase != desc->n) return TPLVM__FAIL(ctx, TPLVM_ERR_PHASE_LENGTH, "bc: n_phase != n");
  if (!tplvm__all_finite(desc->phase, n))
    return TPLVM__FAIL(ctx, TPLVM_ERR_NOT_FINITE, "bc: phase");
  if (!(desc->phase_gamma > 0.0) || desc->phase_gamma > DBL_MAX)
    return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_HYPERPARAMETER, "bc: phase_gamma");
  return TPLVM_OK;
}

static double tplvm__max_abs_2d(const double *a, size_t rows, size_t cols, size_t ld) {
  double big = 0.0;
  size_t i, j;
  for (i = 0; i < rows; ++i)
    for (j = 0; j < cols; ++j) big = fabs(a[i * ld + j]) > big ? fabs(a[i * ld + j]) : big;
  return big;
}

/* Every check on a description before anything is allocated; fills *s. */
static tplvm_result tplvm__gplvm_validate(const tplvm_context *ctx, const tplvm_gplvm_desc *desc,
                                          tplvm_backend *backend, tplvm__gshape *s) {
  tplvm_result r;
  size_t ldy;
  if (!desc || !desc->y) return TPLVM__FAIL(ctx, TPLVM_ERR_NULL_ARGUMENT, "gplvm: desc");
  if (desc->n < 2) return TPLVM__FAIL(ctx, TPLVM_ERR_TOO_FEW_POINTS, "gplvm: n < 2");
  if (desc->d < 1) return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_SIZE, "gplvm: d < 1");
  if (desc->q < 1 || desc->q > desc->d || desc->q > TPLVM_MAX_LATENT)
    return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_LATENT_DIM,
                       "gplvm: q must be in [1, min(d, TPLVM_MAX_LATENT)]");
  ldy = desc->ldy ? desc->ldy : (size_t)desc->d;
  if (ldy < (size_t)desc->d) return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_STRIDE, "gplvm: ldy < d");
  if (!tplvm__flag_ok(desc->scale_data))
    return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_FLAG, "gplvm: scale_data");
  if (!tplvm__flag_ok(desc->no_hyper_prior))
    return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_FLAG, "gplvm: no_hyper_prior");
  if (!tplvm__flag_ok(desc->include_constants))
    return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_FLAG, "gplvm: include_constants");
  if (!tplvm__flag_ok(desc->no_centre))
    return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_FLAG, "gplvm: no_centre");
  if (!(desc->x_prior_precision >= 0.0) || desc->x_prior_precision > DBL_MAX)
    return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_VARIANCE, "gplvm: x_prior_precision");
  s->n = (size_t)desc->n;
  s->d = (size_t)desc->d;
  s->q = (size_t)desc->q;
  if ((r = tplvm__sparse_validate(ctx, desc, s)) < 0) return r;
  if (!tplvm__size_ok(s->n, ldy, 1) || !tplvm__size_ok(s->n, s->d, 4) ||
      !tplvm__size_ok(s->n, TPLVM__MAX(s->sp_m, s->sp_dm), 8) ||
      ((!s->sp_m || (desc->dynamics.n_sequences > 0 && !s->sp_dm) ||
        (desc->bc_k && !(desc->bc_cols > 0 && desc->bc_cols < desc->n)) || desc->bc_phase) &&
       !tplvm__size_ok(s->n, s->n, 3))) /* the N x N matrices the exact parts need */
    return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_SIZE, "gplvm: too large");
  if (!tplvm__all_finite_2d(desc->y, desc->n, desc->d, ldy))
    return TPLVM__FAIL(ctx, TPLVM_ERR_NOT_FINITE, "gplvm: Y has NaN or Inf");
  if (tplvm__max_abs_2d(desc->y, s->n, s->d, ldy) > 1e300)
    return TPLVM__FAIL(ctx, TPLVM_ERR_DATA_RANGE, "gplvm: |Y| > 1e300");
  if (desc->x_init && !tplvm__all_finite(desc->x_init, s->n * s->q))
    return TPLVM__FAIL(ctx, TPLVM_ERR_NOT_FINITE, "gplvm: x_init has NaN or Inf");
  if (desc->kernel && (r = tplvm_kernel_validate(desc->kernel)) < 0)
    return TPLVM__FAIL(ctx, r, "gplvm: invalid kernel");
  if (desc->kernel && !tplvm__kernel_dims_ok(desc->kernel, desc->q))
    return TPLVM__FAIL(ctx, TPLVM_ERR_KERNEL_DIMS, "gplvm: kernel's RBF_ARD dims != q");
  if ((r = tplvm__resolve_backend(ctx, desc->n, backend)) < 0)
    return TPLVM__FAIL(ctx, r, "gplvm: backend not available");
  if ((r = tplvm__dyn_validate(ctx, desc)) < 0) return r;
  if ((r = tplvm__ll_validate(ctx, desc)) < 0) return r;
  if ((r = tplvm__bc_validate(ctx, desc, &s->nbc, &s->nph)) < 0) return r;
  s->bc_s = desc->bc_cols > 0 ? (size_t)desc->bc_cols : s->n;
  s->dyn = desc->dynamics.n_sequences > 0;
  s->nact = s->dyn ? (size_t)(desc->dynamics.n_activities ? desc->dynamics.n_activities : 1) : 0;
  s->ll_k = desc->ll_nbr ? (size_t)desc->ll_k : 0;
  return TPLVM_OK;
}

/* The model's arrays in one block: with base NULL counts the doubles, else hands them out. */
static size_t tplvm__gplvm_layout(tplvm_gplvm *m, const tplvm__gshape *s, double *base) {
  size_t n = s->n, d = s->d, q = s->q;
  tplvm__carve c;
  c.base = base;
  c.at = 0;
  m->la.dim = (int)TPLVM__MAX(n, d);
  m->la.nws = tplvm__ctx_nws(&m->ctx); /* one workspace per task of the context's hook */
  m->la.par = m->la.nws > 1 ? &m->ctx.parallel : NULL;
  m->la.work = tplvm__take64(&c, (size_t)m->la.nws * tplvm__la_work_size(m->la.dim));
  /* K, or the constraints' fit (bc_s x bc_s); the posterior's factor, or L_uu */
  if (!s->sp_m || s->nbc) m->w = tplvm__take(&c, !s->sp_m ? n * n : s->bc_s * s->bc_s);
  m->post_l = tplvm__take(
      &c, !s->sp_m ? n * n : TPLVM__MAX(s->sp_m * s->sp_m, s->nbc ? s->bc_s * s->bc_s : 0u));
  if (s->sp_m) m->post_la = tplvm__take(&c, s->sp_m * s->sp_m);
  if (s->sp_m || s->sp_dm) {
    size_t mx = TPLVM__MAX(s->sp_m, s->sp_dm);
    tplvm__spw_layout(&m->spw, &c, n, mx, TPLVM__MAX(d, q), q);
    m->z = tplvm__take(&c, s->sp_m * q);
    m->dz = tplvm__take(&c, s->nact * s->sp_dm * q);
  }
  m->y = tplvm__take(&c, n * d);
  m->alpha = tplvm__take(&c, n * d);
  m->post_alpha = tplvm__take(&c, n * d);
  m->mean = tplvm__take(&c, d);
  m->scale = tplvm__take(&c, d);
  m->x = tplvm__take(&c, n * q);
  m->xt = tplvm__take(&c, q * n);
  m->dxt = tplvm__take(&c, q * n);
  m->kscr = tplvm__take(&c, (2u * TPLVM_KERNEL_MAX_NODES + 5u) * n);
  m->gbuf = tplvm__take(&c, n * q + (size_t)TPLVM_KERNEL_MAX_PARAMS * (1 + TPLVM_MAX_ACTIVITIES) +
                                (s->sp_m + s->nact * s->sp_dm) * q + 64);
  m->post_xt = tplvm__take(&c, n * q);
  if (s->nbc) {
    m->bc_k = tplvm__take(&c, s->nbc * n * s->bc_s);
    m->bc_x = tplvm__take(&c, n * q);
    m->u = tplvm__take(&c, n * q + s->nbc + s->nph);
  }
  if (s->ll_k) {
    m->ll_w = tplvm__take(&c, q * n * s->ll_k);
    m->ll_r = tplvm__take(&c, n);
    m->ll_on = (unsigned char *)(void *)tplvm__take(&c, (q + 7) / 8);
  }
  if (s->dyn) {
    /* one activity's K (sparse: the mixture subset's), every activity's factors */
    m->kx = tplvm__take(&c, s->sp_dm ? (size_t)TPLVM__MIX_MAX * TPLVM__MIX_MAX : n * n);
    m->dpost_l = tplvm__take(&c, s->sp_dm ? 2u * s->nact * s->sp_dm * s->sp_dm : n * n);
    m->zin = tplvm__take(&c, n * q);
    m->zout = tplvm__take(&c, n * q);
    m->za = tplvm__take(&c, n * q);
    m->zt = tplvm__take(&c, n * q);
    m->dpost_xt = tplvm__take(&c, n * q);
    m->dpost_a = tplvm__take(&c, n * q);
    m->mix_xt = tplvm__take(&c, s->nact * TPLVM__MIX_MAX * q);
    m->mix_linv = tplvm__take(&c, s->nact * TPLVM__MIX_PACKED);
    m->mix_tmp = tplvm__take(&c, (size_t)TPLVM__MIX_MAX * TPLVM__MIX_MAX);
  }
  return c.at;
}

/* Back-constraint slots, the given kernel matrices and the phases' kernels. */
static void tplvm__bc_setup(tplvm_gplvm *m, const tplvm_gplvm_desc *desc, const tplvm__gshape *s) {
  size_t n = s->n;
  int i, slot = 0;
  m->n_bc = (int)s->nbc;
  m->bc_s = (int)s->bc_s;
  for (i = 0; i < desc->q; ++i) {
    int fixed = desc->bc_k && desc->bc_k[i], ph = desc->bc_phase && desc->bc_phase[i];
    m->bc_slot[i] = fixed || ph ? slot++ : -1;
    m->bc_phase[i] = (unsigned char)(ph ? desc->bc_phase[i] : 0);
    if (fixed)
      memcpy(m->bc_k + (size_t)m->bc_slot[i] * n * s->bc_s, desc->bc_k[i],
             n * s->bc_s * sizeof(double));
  }
  if (s->nph) {
    m->n_ph = (int)s->nph;
    m->ph_gamma = desc->phase_gamma;
    memcpy(m->u + n * s->q + s->nbc, desc->phase, s->nph * sizeof(double));
    tplvm__ph_kernels(m, m->u + n * s->q + s->nbc);
  }
}

/* Centre Y into m->y and scale it. With scale_data each channel is divided by its std, except
   channels whose spread is rounding noise next to their mean (std <= 1e-9 (|mean| + the
   largest channel std)); those, and without scale_data every channel, are divided by one
   common scale c: 1, unless the largest channel std lies outside [2^-256, 2^256], where c is
   the power of two nearest it (so squares and kernel variances stay finite; the kernel then
   describes Y / c, as with scale_data it describes the scaled channels). Sums run on values
   divided by a power of two at the channel's largest magnitude: they cannot overflow, and
   where the plain sums would not, they are the same to the bit. */
static void tplvm__gplvm_normalise(tplvm_gplvm *m, const tplvm_gplvm_desc *desc) {
  size_t ldy = desc->ldy ? desc->ldy : (size_t)desc->d, n = (size_t)m->n, d = (size_t)m->d, i, j;
  double top = 0.0, c = 1.0;
  int e;
  for (j = 0; j < d; ++j) { /* m->y: (y - mean) / s_j, m->scale: the std, for now */
    double big = 0.0, mu = 0.0, ss = 0.0, s;
    for (i = 0; i < n; ++i)
      big = fabs(desc->y[i * ldy + j]) > big ? fabs(desc->y[i * ldy + j]) : big;
    (void)frexp(big, &e);
    s = big > 0.0 ? ldexp(1.0, e) : 1.0; /* |y / s| < 1 */
    for (i = 0; i < n && !desc->no_centre; ++i) mu += desc->y[i * ldy + j] / s;
    mu = mu / (double)n * s;
    for (i = 0; i < n; ++i) {
      double v = desc->y[i * ldy + j] / s - mu / s;
      m->y[i * d + j] = v;
      ss += v * v;
    }
    m->mean[j] = mu;
    m->scale[j] = sqrt(ss / (double)n) * s;
    m->alpha[j] = s; /* the alpha buffer is free until the first posterior */
    top = m->scale[j] > top ? m->scale[j] : top;
  }
  if (top > 0.0 && (top > ldexp(1.0, 256) || top < ldexp(1.0, -256))) {
    (void)frexp(top, &e);
    c = ldexp(1.0, e);
  }
  for (j = 0; j < d; ++j) {
    double sd = m->scale[j], s = m->alpha[j];
    m->scale[j] = (m->scale_data && sd >= DBL_MIN && sd > 1e-9 * (fabs(m->mean[j]) + top)) ? sd : c;
    for (i = 0; i < n; ++i) m->y[i * d + j] = m->y[i * d + j] * s / m->scale[j];
  }
}

/* The starting point: X (given or PCA), the default kernel from the data's variance, the
   back-constraints' fit to X, and the posterior at it. */
static tplvm_result tplvm__gplvm_start(tplvm_gplvm *m, const tplvm_gplvm_desc *desc) {
  size_t nd = (size_t)m->n * m->d, i;
  tplvm_result r;
  if (desc->x_init)
    memcpy(m->x, desc->x_init, (size_t)m->n * m->q * sizeof(double));
  else if ((r = tplvm__pca(&m->ctx, &m->la, m->n, m->d, m->q, m->y, m->x)) < 0)
    return r;
  if (desc->kernel) {
    m->kernel = *desc->kernel;
  } else {
    double v = 0.0;
    for (i = 0; i < nd; ++i) v += m->y[i] * m->y[i];
    v /= (double)m->n * (double)m->d;
    if (!(v > 1e-300)) v = 1.0;
    if ((r = tplvm_kernel_init_rbf_white(&m->kernel, v, 1.0, 100.0 / v)) < 0)
      return TPLVM__FAIL(&m->ctx, r, "gplvm: default kernel from the data's variance");
  }
  if (m->n_bc && (r = tplvm__bc_init(m)) < 0) return r;
  tplvm__sparse_start(m, desc);
  return tplvm__gplvm_posterior(m, m->x, NULL, &m->kernel, m->dkern);
}

TPLVM_DEF tplvm_result tplvm_gplvm_create(const tplvm_context *ctx, const tplvm_gplvm_desc *desc,
                                          tplvm_gplvm **out) {
  tplvm__gshape s;
  tplvm_backend backend = TPLVM_BACKEND_BUILTIN; /* set by validate (quiets -O1) */
  tplvm_gplvm *m;
  tplvm_result r;
  if (!out) return TPLVM__FAIL(ctx, TPLVM_ERR_NULL_ARGUMENT, "gplvm: out");
  if ((r = tplvm__gplvm_validate(ctx, desc, &backend, &s)) < 0) return r;
  m = (tplvm_gplvm *)tplvm__alloc(ctx, sizeof *m);
  if (!m) return TPLVM__FAIL(ctx, TPLVM_ERR_OUT_OF_MEMORY, "gplvm: model");
  memset(m, 0, sizeof *m);
  if (ctx) m->ctx = *ctx;
  m->ctx.backend = m->la.backend = backend;
  m->n = desc->n;
  m->d = desc->d;
  m->q = desc->q;
  m->scale_data = desc->scale_data;
  m->hyper_prior = !desc->no_hyper_prior;
  m->constants = desc->include_constants;
  m->lambda = desc->x_prior_precision;
  m->block = (double *)tplvm__alloc(ctx, tplvm__gplvm_layout(m, &s, NULL) * sizeof(double));
  if (!m->block) {
    tplvm__free(ctx, m);
    return TPLVM__FAIL(ctx, TPLVM_ERR_OUT_OF_MEMORY, "gplvm: workspace");
  }
  tplvm__gplvm_layout(m, &s, m->block);
  if (s.nbc) tplvm__bc_setup(m, desc, &s);
  if ((s.ll_k && (r = tplvm__ll_setup(m, desc)) < 0) ||
      (s.dyn && (r = tplvm__dyn_setup(m, desc)) < 0)) {
    tplvm_gplvm_destroy(m);
    return r;
  }
  tplvm__sparse_setup(m, desc);
  tplvm__gplvm_normalise(m, desc);
  if ((r = tplvm__gplvm_start(m, desc)) < 0) {
    tplvm_gplvm_destroy(m);
    return r;
  }
  *out = m;
  return TPLVM_OK;
}

TPLVM_DEF void tplvm_gplvm_destroy(tplvm_gplvm *m) {
  tplvm_context ctx;
  if (!m) return;
  ctx = m->ctx;
  tplvm__free(&ctx, m->ib);
  tplvm__free(&ctx, m->ll_nbr);
  tplvm__free(&ctx, m->block);
  tplvm__free(&ctx, m);
}

TPLVM_DEF int tplvm_gplvm_num_params(const tplvm_gplvm *m) {
  if (!m) return 0;
  return m->n * m->q + m->kernel.n_params + (m->fix_dyn ? 0 : m->n_act * m->n_dyn_params) +
         tplvm__nz(m) + m->n_bc + m->n_ph;
}

TPLVM_DEF tplvm_result tplvm_gplvm_get_params(const tplvm_gplvm *m, tplvm_real *p) {
  if (!m || !p)
    return TPLVM__FAIL(TPLVM__CTX(m), TPLVM_ERR_NULL_ARGUMENT, "gplvm_get_params: m or p NULL");
  /* the latent block: X, or with back-constraints a in the constrained columns */
  memcpy(p, m->n_bc ? m->u : m->x, (size_t)m->n * m->q * sizeof(double));
  p += (size_t)m->n * m->q;
  memcpy(p, m->kernel.log_params, (size_t)m->kernel.n_params * sizeof(double));
  p += m->kernel.n_params;
  if (!m->fix_dyn) {
    int a;
    for (a = 0; a < m->n_act; ++a, p += m->n_dyn_params)
      memcpy(p, m->dkern[a].log_params, (size_t)m->n_dyn_params * sizeof(double));
  }
  if (tplvm__nz(m)) { /* the pose GP's inducing inputs, then each activity's */
    memcpy(p, m->z, (size_t)m->sp_m * m->q * sizeof(double));
    memcpy(p + (size_t)m->sp_m * m->q, m->dz, (size_t)m->dz_off[m->n_act] * m->q * sizeof(double));
    p += tplvm__nz(m);
  }
  if (m->n_bc) memcpy(p, m->u + (size_t)m->n * m->q, (size_t)(m->n_bc + m->n_ph) * sizeof(double));
  return TPLVM_OK;
}

/* The latent positions the packed vector p stands for: p itself, or with back-constraints
   the regression, computed into the model's bc_x. */
static const double *tplvm__gplvm_latent_of(tplvm_gplvm *m, const double *p) {
  size_t np = (size_t)tplvm_gplvm_num_params(m);
  if (!m->n_bc) return p;
  if (m->n_ph) tplvm__ph_kernels(m, p + np - m->n_ph);
  tplvm__bc_latent(m, p, p + np - m->n_bc - m->n_ph, m->bc_x);
  return m->bc_x;
}

/* Kernels at packed parameters p: the pose kernel into k, the dynamics kernels into dk. */
static tplvm_result tplvm__gplvm_unpack(const tplvm_gplvm *m, const double *p, tplvm_kernel *k,
                                        tplvm_kernel *dk) {
  size_t nq = (size_t)m->n * m->q;
  int i, a;
  if (!tplvm__all_finite(p, (size_t)tplvm_gplvm_num_params(m))) return TPLVM_ERR_NOT_FINITE;
  *k = m->kernel;
  p += nq;
  for (i = 0; i < k->n_params; ++i) {
    if (!(fabs(p[i]) < 700.0)) return TPLVM_ERR_NOT_FINITE;
    k->log_params[i] = p[i];
  }
  p += k->n_params;
  for (a = 0; a < m->n_act; ++a) {
    dk[a] = m->dkern[a];
    if (m->fix_dyn) continue;
    for (i = 0; i < m->n_dyn_params; ++i) {
      if (!(fabs(p[i]) < 700.0)) return TPLVM_ERR_NOT_FINITE;
      dk[a].log_params[i] = p[i];
    }
    p += m->n_dyn_params;
  }
  return TPLVM_OK;
}

TPLVM_DEF tplvm_result tplvm_gplvm_set_params(tplvm_gplvm *m, const tplvm_real *p) {
  tplvm_kernel k, dk[TPLVM_MAX_ACTIVITIES];
  tplvm_result r;
  const double *x;
  if (!m || !p)
    return TPLVM__FAIL(TPLVM__CTX(m), TPLVM_ERR_NULL_ARGUMENT, "gplvm_set_params: m or p NULL");
  if ((r = tplvm__gplvm_unpack(m, p, &k, dk)) < 0) return TPLVM__FAIL(&m->ctx, r, "gplvm: params");
  x = tplvm__gplvm_latent_of(m, p);
  if ((r = tplvm__gplvm_posterior(m, x, p, &k, dk)) < 0) {
    tplvm__gplvm_posterior(m, m->x, NULL, &m->kernel, m->dkern); /* restore the old posterior */
    return r;
  }
  memcpy(m->x, x, (size_t)m->n * m->q * sizeof(double));
  if (tplvm__nz(m)) {
    memcpy(m->z, tplvm__zp(m, p), (size_t)m->sp_m * m->q * sizeof(double));
    memcpy(m->dz, p + tplvm__zoff(m) + (size_t)m->sp_m * m->q,
           (size_t)m->dz_off[m->n_act] * m->q * sizeof(double));
  }
  if (m->n_bc) {
    memcpy(m->u, p, (size_t)m->n * m->q * sizeof(double));
    memcpy(m->u + (size_t)m->n * m->q, p + (size_t)tplvm_gplvm_num_params(m) - m->n_bc - m->n_ph,
           (size_t)(m->n_bc + m->n_ph) * sizeof(double));
  }
  m->kernel = k;
  memcpy(m->dkern, dk, (size_t)m->n_act * sizeof(tplvm_kernel));
  return TPLVM_OK;
}

/* The paper's kernel (RBF + WHITE) on the model's hook: K(X,X)'s rows split by equal work
   (rows are independent: any split gives the same bits), and, with AVX-512 and q <= 4, the
   gradient contraction over TPLVM__GRAD_CHUNKS fixed chunks of rows, each into its own
   partial dX and sums in m->kscr, added up in chunk order (so every thread count, one
   included, gives the same bits). */
#define TPLVM__GRAD_CHUNKS 8
typedef struct tplvm__rbfw_job {
  const tplvm__kplan *p;
  int n, q, bounds[TPLVM__GRAD_CHUNKS + 1];
  const double *xt, *g;
  double *kmat, *part;
  size_t ld, pst;
} tplvm__rbfw_job;

static void tplvm__rbfw_kernel_task(void *arg, int t) {
  const tplvm__rbfw_job *J = (const tplvm__rbfw_job *)arg;
  int i;
  for (i = J->bounds[t]; i < J->bounds[t + 1]; ++i)
    tplvm__rbfw_row(J->p, J->n, J->q, J->xt, i, J->kmat + (size_t)i * J->ld);
}

/* Equal-work bounds of T chunks of the lower triangle's n rows. */
static void tplvm__tri_bounds(int n, int T, int *bounds) {
  int t;
  bounds[0] = 0;
  for (t = 1; t < T; ++t) {
    int r = (int)(n * sqrt((double)t / T));
    bounds[t] = r < bounds[t - 1] ? bounds[t - 1] : r;
  }
  bounds[T] = n;
}

static void tplvm__pose_kernel(tplvm_gplvm *m, const tplvm_kernel *k, const tplvm__kplan *plan) {
  const tplvm_parallel *par = m->la.par;
  int T = par && par->run ? TPLVM__MIN(TPLVM__MIN(m->la.nws, par->n_threads), 64) : 1;
  tplvm__rbfw_job J;
  if (!plan->rbfw || T < 2 || 64.0 * m->n * m->n * m->q < TPLVM__PAR_MIN_WORK) { /* an exp ~ 64 */
    tplvm__kernel_sym(k, plan, m->n, m->q, m->xt, m->w, (size_t)m->n, 0, m->kscr);
    return;
  }
  if (T > TPLVM__GRAD_CHUNKS) T = TPLVM__GRAD_CHUNKS;
  J.p = plan;
  J.n = m->n;
  J.q = m->q;
  J.xt = m->xt;
  J.kmat = m->w;
  J.ld = (size_t)m->n;
  tplvm__tri_bounds(m->n, T, J.bounds);
  par->run(tplvm__rbfw_kernel_task, &J, T, par->user_data);
}

#ifdef TPLVM__SIMD_AVX512
static void tplvm__rbfw_grad_task(void *arg, int t) {
  const tplvm__rbfw_job *J = (const tplvm__rbfw_job *)arg;
  double *dxt = J->part + (size_t)t * J->pst, *s0 = dxt + (size_t)J->q * J->n, *s1 = s0 + 8;
  memset(dxt, 0, J->pst * sizeof(double));
  tplvm__rbfw_rows_fused(J->p, J->n, J->q, J->xt, J->g, J->ld, J->bounds[t], J->bounds[t + 1], dxt,
                         s0, s1, s1 + 8);
}
#endif

/* The gradient contraction of the pose term's dL/dK (lower triangle in m->w) into m->dxt and
   gth: the paper's kernel by chunks of rows (above) where it can, else tplvm__kernel_grad_sym. */
static void tplvm__pose_grad(tplvm_gplvm *m, const tplvm_kernel *k, const tplvm__kplan *plan,
                             double *gth) {
#ifdef TPLVM__SIMD_AVX512
  int n = m->n, q = m->q, t, i, c;
  size_t pst = (size_t)q * n + 17u;
  if (plan->rbfw && q <= 4 && n >= 64 &&
      TPLVM__GRAD_CHUNKS * pst <= (2u * TPLVM_KERNEL_MAX_NODES + 5u) * (size_t)n) { /* kscr */
    const tplvm_parallel *par = m->la.par;
    double s0[8], s1[8], sdiag = 0.0;
    tplvm__rbfw_job J;
    J.p = plan;
    J.n = n;
    J.q = q;
    J.xt = m->xt;
    J.g = m->w;
    J.ld = (size_t)n;
    J.part = m->kscr;
    J.pst = pst;
    tplvm__tri_bounds(n, TPLVM__GRAD_CHUNKS, J.bounds);
    if (par && par->run && m->la.nws > 1)
      par->run(tplvm__rbfw_grad_task, &J, TPLVM__GRAD_CHUNKS, par->user_data);
    else
      for (t = 0; t < TPLVM__GRAD_CHUNKS; ++t) tplvm__rbfw_grad_task(&J, t);
    memset(m->dxt, 0, (size_t)q * n * sizeof(double));
    memset(s0, 0, sizeof s0);
    memset(s1, 0, sizeof s1);
    for (t = 0; t < TPLVM__GRAD_CHUNKS; ++t) { /* in chunk order */
      const double *pd = m->kscr + (size_t)t * pst, *p0 = pd + (size_t)q * n, *p1 = p0 + 8;
      for (c = 0; c < q * n; ++c) m->dxt[c] += pd[c];
      for (i = 0; i < 8; ++i) {
        s0[i] += p0[i];
        s1[i] += p1[i];
      }
      sdiag += p1[8];
    }
    tplvm__rbfw_dtheta(plan, s0, s1, sdiag, gth);
    return;
  }
#endif
  tplvm__kernel_grad_sym(k, plan, m->n, m->q, m->xt, m->w, (size_t)m->n, 1, m->dxt, gth, m->kscr);
}

/* The pose term of Eq. 1, D/2 ln|K| + 1/2 tr(K^-1 Y Y^T), with kernel k at the latent points
   whose transpose is in m->xt, into *val; with gth, its gradient: in X into m->dxt (q x n) and
   in the log hyperparameters into gth. */
static tplvm_result tplvm__exact_pose(tplvm_gplvm *m, const tplvm_kernel *k, double *val,
                                      double *gth) {
  int n = m->n, d = m->d, i;
  size_t nn = (size_t)n;
  double logdet, tr = 0.0;
  tplvm__kplan plan;
  tplvm__kernel_plan(k, &plan);
  /* Eq. 1: K = K_Y(X, X), lower triangle, factor in place */
  tplvm__pose_kernel(m, k, &plan);
  if (tplvm__la_chol(&m->la, n, m->w, nn)) return TPLVM_ERR_NOT_PD;
  logdet = tplvm__logdet_factor(n, m->w, nn);
  if (gth) { /* K^-1 is needed anyway: alpha = K^-1 Y by one product, tr = sum Y .* alpha */
    tplvm__la_inverse_apply(&m->la, n, d, m->w, nn, m->y, (size_t)d, m->alpha, (size_t)d);
    for (i = 0; i < n * d; ++i) tr += m->y[i] * m->alpha[i];
  } else { /* tr(K^-1 Y Y^T) = |L^-1 Y|_F^2 */
    memcpy(m->alpha, m->y, nn * d * sizeof(double));
    tplvm__la_trsm(&m->la, 0, n, d, m->w, nn, m->alpha, (size_t)d);
    for (i = 0; i < n * d; ++i) tr += m->alpha[i] * m->alpha[i];
  }
  /* Eq. 5 first terms: D/2 ln|K| + 1/2 tr(K^-1 Y Y^T) */
  *val = 0.5 * d * logdet + 0.5 * tr;
  if (!gth || *val != *val || fabs(*val) > DBL_MAX) return TPLVM_OK;
  /* dL/dK = 1/2 (D K^-1 - K^-1 Y Y^T K^-1), lower triangle, by one rank-d update */
  tplvm__la_syrk(&m->la, n, d, -0.5, m->alpha, (size_t)d, 0.5 * d, m->w, nn);
  tplvm__pose_grad(m, k, &plan, gth);
  return TPLVM_OK;
}

/* The same term in its sparse form (NOTES: sparse approximations) on inducing inputs z; with
   gth, the gradient in X into m->dxt, in the hyperparameters into gth, in z into gz. */
static tplvm_result tplvm__sparse_pose(tplvm_gplvm *m, const tplvm_kernel *k, const double *x,
                                       const double *z, double *val, double *gth, double *gz) {
  tplvm__sgp sg;
  tplvm_result r;
  tplvm__sgp_pose(m, x, z, &sg);
  if ((r = tplvm__sparse_core(m, &sg, k, &m->spw, val)) < 0) return r;
  if (!gth || *val != *val || fabs(*val) > DBL_MAX) return TPLVM_OK;
  memset(m->dxt, 0, (size_t)m->q * m->n * sizeof(double));
  memset(gth, 0, (size_t)k->n_params * sizeof(double));
  tplvm__sparse_grad(m, &sg, &m->spw, 1.0, m->dxt, gz, NULL, gth);
  return TPLVM_OK;
}

TPLVM_DEF tplvm_result tplvm_gplvm_objective(tplvm_gplvm *m, const tplvm_real *p, tplvm_real *f,
                                             tplvm_real *grad) {
  static const double LN2PI = 1.8378770664093454836;
  int n, d, q, i, c;
  size_t nn, nq;
  tplvm_kernel k, dk[TPLVM_MAX_ACTIVITIES];
  tplvm_result r;
  double val, xx = 0.0, *g;
  const double *x;
  if (!m || !p || !f)
    return TPLVM__FAIL(TPLVM__CTX(m), TPLVM_ERR_NULL_ARGUMENT, "gplvm_objective: m or p or f NULL");
  g = grad ? m->gbuf : NULL; /* the caller's grad is written only on success */
  n = m->n;
  d = m->d;
  q = m->q;
  nn = (size_t)n;
  nq = nn * q;
  if ((r = tplvm__gplvm_unpack(m, p, &k, dk)) < 0)
    return TPLVM__FAIL(TPLVM__CTX(m), r, "gplvm_objective: parameters");
  x = tplvm__gplvm_latent_of(m, p); /* back-constraints: Eq. 3 */
  tplvm__transpose(n, q, x, (size_t)q, m->xt, nn);
  if (m->sp_m) { /* Eq. 1 with K replaced by its sparse form */
    if ((r = tplvm__sparse_pose(m, &k, x, tplvm__zp(m, p), &val, g ? g + nq : NULL,
                                g ? (m->sp_fix ? m->spw.gz : g + tplvm__zoff(m)) : NULL)) < 0)
      return TPLVM__FAIL(TPLVM__CTX(m), r, "gplvm_objective: sparse K_uu or A not PD");
  } else if ((r = tplvm__exact_pose(m, &k, &val, g ? g + nq : NULL)) < 0) {
    return TPLVM__FAIL(TPLVM__CTX(m), r, "gplvm_objective: K not positive definite");
  }
  if (m->hyper_prior)
    for (i = 0; i < k.n_params; ++i) val += k.log_params[i];
  if (m->lambda > 0.0) {
    for (i = 0; i < (int)nq; ++i) xx += x[i] * x[i];
    val += 0.5 * m->lambda * xx;
  }
  if (m->constants) {
    val += 0.5 * (double)n * d * LN2PI;
    if (m->lambda > 0.0) val += 0.5 * (double)nq * (LN2PI - log(m->lambda));
  }
  if (val != val || fabs(val) > DBL_MAX)
    return TPLVM__FAIL(TPLVM__CTX(m), TPLVM_ERR_NOT_FINITE, "gplvm_objective: value not finite");
  if (g) {
    for (i = 0; i < n; ++i)
      for (c = 0; c < q; ++c)
        g[(size_t)i * q + c] = m->dxt[(size_t)c * nn + i] + m->lambda * x[(size_t)i * q + c];
    if (m->hyper_prior)
      for (i = 0; i < k.n_params; ++i) g[nq + i] += 1.0;
  }
  if (m->ll_k) tplvm__ll_objective(m, x, &val, g);
  if (m->n_act && (r = tplvm__dyn_objective(m, x, p, dk, &val, g, g ? g + nq + k.n_params : NULL,
                                            g && !m->sp_fix ? g + tplvm__zoff(m) : NULL)) < 0)
    return r;
  if (m->n_ph && g) /* through the kernels of the learnt phase, before g becomes dL/da */
    tplvm__ph_grad(m, p, g, g + (size_t)tplvm_gplvm_num_params(m) - m->n_ph);
  if (m->n_bc && g) /* dL/da = K_c dL/dx_c, dL/da_c0 = sum_i dL/dx_ic */
    tplvm__bc_chain(m, g, g + (size_t)tplvm_gplvm_num_params(m) - m->n_bc - m->n_ph,
                    m->alpha /* free again: n of its n x d entries */);
  if (val != val || fabs(val) > DBL_MAX)
    return TPLVM__FAIL(TPLVM__CTX(m), TPLVM_ERR_NOT_FINITE, "gplvm_objective: value not finite");
  if (grad) memcpy(grad, g, (size_t)tplvm_gplvm_num_params(m) * sizeof(double));
  *f = val;
  return TPLVM_OK;
}
static tplvm_real tplvm__gplvm_eval_cb(void *user, const tplvm_real *x, tplvm_real *g, int n) {
  double f;
  (void)n;
  if (tplvm_gplvm_objective((tplvm_gplvm *)user, x, &f, g) < 0) return HUGE_VAL;
  return f;
}

typedef struct tplvm__fit_progress {
  tplvm_gplvm *model;
  tplvm_progress_fn fn;
  void *user;
} tplvm__fit_progress;

static tplvm_real tplvm__fit_eval(void *user, const tplvm_real *x, tplvm_real *g, int n) {
  return tplvm__gplvm_eval_cb(((tplvm__fit_progress *)user)->model, x, g, n);
}

static int tplvm__fit_progress_cb(void *user, const tplvm_lbfgs_progress *pr) {
  tplvm__fit_progress *fp = (tplvm__fit_progress *)user;
  return fp->fn ? fp->fn(fp->user, pr) : 0;
}

TPLVM_DEF tplvm_result tplvm_gplvm_fit(tplvm_gplvm *m, const tplvm_lbfgs_param *param,
                                       tplvm_progress_fn progress, void *user,
                                       tplvm_lbfgs_info *report) {
  tplvm_lbfgs_param prm;
  tplvm__fit_progress fp;
  tplvm_result r, r2;
  int np;
  double *p;
  void *work;
  size_t wbytes;
  if (!m) return TPLVM__FAIL(TPLVM__CTX(m), TPLVM_ERR_NULL_ARGUMENT, "gplvm_fit: m NULL");
  if (param)
    prm = *param;
  else
    tplvm_lbfgs_param_init(&prm);
  if ((r = tplvm_lbfgs_param_validate(&prm)) < 0)
    return TPLVM__FAIL(&m->ctx, r, tplvm__lbfgs_field(r));
  np = tplvm_gplvm_num_params(m);
  wbytes = tplvm_lbfgs_workspace_size(np, prm.m);
  if (!wbytes)
    return TPLVM__FAIL(TPLVM__CTX(m), TPLVM_ERR_INVALID_SIZE, "gplvm_fit: workspace size");
  p = (double *)tplvm__alloc(&m->ctx, wbytes + (size_t)np * sizeof(double));
  if (!p) return TPLVM__FAIL(&m->ctx, TPLVM_ERR_OUT_OF_MEMORY, "fit: workspace");
  work = p + np;
  tplvm_gplvm_get_params(m, p);
  { /* a start where the objective itself fails (K not PD) reports that cause */
    double f0;
    if ((r = tplvm_gplvm_objective(m, p, &f0, NULL)) < 0) {
      tplvm__free(&m->ctx, p);
      return TPLVM__FAIL(&m->ctx, r, "fit: objective fails at the starting point");
    }
  }
  fp.model = m;
  fp.fn = progress;
  fp.user = user;
  r = tplvm_lbfgs(&m->ctx, np, p, NULL, tplvm__fit_eval, tplvm__fit_progress_cb, &fp, &prm, work,
                  report);
  if (r >= 0 && (r2 = tplvm_gplvm_set_params(m, p)) < 0) r = r2;
  tplvm__free(&m->ctx, p);
  return r;
}

TPLVM_DEF tplvm_result tplvm_gplvm_latent(const tplvm_gplvm *m, tplvm_real *x, size_t ldx) {
  int i;
  if (!m || !x)
    return TPLVM__FAIL(TPLVM__CTX(m), TPLVM_ERR_NULL_ARGUMENT, "gplvm_latent: m or x NULL");
  if (ldx < (size_t)m->q)
    return TPLVM__FAIL(TPLVM__CTX(m), TPLVM_ERR_INVALID_STRIDE, "gplvm_latent: ldx < q");
  for (i = 0; i < m->n; ++i)
    memcpy(x + (size_t)i * ldx, m->x + (size_t)i * m->q, (size_t)m->q * sizeof(double));
  return TPLVM_OK;
}

TPLVM_DEF tplvm_result tplvm_gplvm_kernel(const tplvm_gplvm *m, tplvm_kernel *k) {
  if (!m || !k)
    return TPLVM__FAIL(TPLVM__CTX(m), TPLVM_ERR_NULL_ARGUMENT, "gplvm_kernel: m or k NULL");
  *k = m->kernel;
  return TPLVM_OK;
}

TPLVM_DEF tplvm_result tplvm_gplvm_dynamics_kernel(const tplvm_gplvm *m, int activity,
                                                   tplvm_kernel *k) {
  if (!m || !k)
    return TPLVM__FAIL(TPLVM__CTX(m), TPLVM_ERR_NULL_ARGUMENT,
                       "gplvm_dynamics_kernel: m or k NULL");
  if (!m->n_act)
    return TPLVM__FAIL(TPLVM__CTX(m), TPLVM_ERR_NO_DYNAMICS, "gplvm_dynamics_kernel: no dynamics");
  if (activity < 0 || activity >= m->n_act)
    return TPLVM__FAIL(TPLVM__CTX(m), TPLVM_ERR_INVALID_ACTIVITY,
                       "gplvm_dynamics_kernel: activity");
  *k = m->dkern[activity];
  return TPLVM_OK;
}

TPLVM_DEF tplvm_result tplvm_gplvm_inducing(const tplvm_gplvm *m, int gp, int *count, tplvm_real *z,
                                            size_t ldz) {
  int nz, c;
  const double *src;
  if (!m || !count)
    return TPLVM__FAIL(TPLVM__CTX(m), TPLVM_ERR_NULL_ARGUMENT, "gplvm_inducing: m or m_out NULL");
  if (gp >= 0 && !m->n_act)
    return TPLVM__FAIL(&m->ctx, TPLVM_ERR_NO_DYNAMICS, "gplvm_inducing: no dynamics");
  if (gp < -1 || gp >= m->n_act)
    return TPLVM__FAIL(&m->ctx, TPLVM_ERR_INVALID_ACTIVITY, "gplvm_inducing: gp");
  if (z && ldz < (size_t)m->q)
    return TPLVM__FAIL(&m->ctx, TPLVM_ERR_INVALID_STRIDE, "gplvm_inducing: ldz < q");
  nz = gp < 0 ? m->sp_m : m->dz_m[gp];
  src = gp < 0 ? m->z : m->dz + (size_t)m->dz_off[gp] * m->q;
  if (z)
    for (c = 0; c < nz; ++c)
      memcpy(z + (size_t)c * ldz, src + (size_t)c * m->q, (size_t)m->q * sizeof(double));
  *count = nz;
  return TPLVM_OK;
}

TPLVM_DEF tplvm_result tplvm_gplvm_normalisation(const tplvm_gplvm *m, tplvm_real *mean,
                                                 tplvm_real *scale) {
  if (!m || (!mean && !scale))
    return TPLVM__FAIL(TPLVM__CTX(m), TPLVM_ERR_NULL_ARGUMENT,
                       "gplvm_normalisation: m or mean or scale NULL");
  if (mean) memcpy(mean, m->mean, (size_t)m->d * sizeof(double));
  if (scale) memcpy(scale, m->scale, (size_t)m->d * sizeof(double));
  return TPLVM_OK;
}

/* ---- summary ---- */

/* Kernel k's node t in natural units: RBF(variance 1.2, inverse width 0.5) + WHITE(...). */
static void tplvm__sum_kernel(tplvm__sb *sb, const tplvm_kernel *k, int t, int in_product) {
  const tplvm_kernel_node *nd = &k->node[t];
  const double *lp = k->log_params + (nd->param >= 0 ? nd->param : 0);
  switch (nd->type) {
    case TPLVM_KERNEL_RBF:
      tplvm__sb_put(sb, "RBF(variance ");
      tplvm__sb_g(sb, exp(lp[0]), 6);
      tplvm__sb_put(sb, ", inverse width ");
      tplvm__sb_g(sb, exp(lp[1]), 6);
      tplvm__sb_put(sb, ")");
      break;
    case TPLVM_KERNEL_RBF_ARD: {
      int c;
      tplvm__sb_put(sb, "RBF_ARD(variance ");
      tplvm__sb_g(sb, exp(lp[0]), 6);
      tplvm__sb_put(sb, ", inverse widths");
      for (c = 0; c < nd->dims; ++c) {
        tplvm__sb_put(sb, " ");
        tplvm__sb_g(sb, exp(lp[1 + c]), 6);
      }
      tplvm__sb_put(sb, ")");
    } break;
    case TPLVM_KERNEL_WHITE:
      tplvm__sb_put(sb, "WHITE(noise variance ");
      tplvm__sb_g(sb, exp(-lp[0]), 6);
      tplvm__sb_put(sb, ")");
      break;
    case TPLVM_KERNEL_BIAS:
      tplvm__sb_put(sb, "BIAS(");
      tplvm__sb_g(sb, exp(lp[0]), 6);
      tplvm__sb_put(sb, ")");
      break;
    case TPLVM_KERNEL_LINEAR:
      tplvm__sb_put(sb, "LINEAR(variance ");
      tplvm__sb_g(sb, exp(lp[0]), 6);
      tplvm__sb_put(sb, ")");
      break;
    case TPLVM_KERNEL_SUM:
      if (in_product) tplvm__sb_put(sb, "(");
      tplvm__sum_kernel(sb, k, nd->a, 0);
      tplvm__sb_put(sb, " + ");
      tplvm__sum_kernel(sb, k, nd->b, 0);
      if (in_product) tplvm__sb_put(sb, ")");
      break;
    default:
      tplvm__sum_kernel(sb, k, nd->a, 1);
      tplvm__sb_put(sb, " * ");
      tplvm__sum_kernel(sb, k, nd->b, 1);
      break;
  }
}

static void tplvm__sum_line(tplvm__sb *sb, const char *a, int v, const char *b) {
  tplvm__sb_put(sb, a);
  tplvm__sb_int(sb, v);
  tplvm__sb_put(sb, b);
}

static void tplvm__summary_text(const tplvm_gplvm *m, tplvm__sb *sb) {
  int c, a, centred = 0, scaled = 0, any;
  for (c = 0; c < m->d; ++c) {
    centred |= m->mean[c] != 0.0;
    scaled |= m->scale[c] != 1.0;
  }
  tplvm__sum_line(sb, m->n_act ? "GPDM: " : "GP-LVM: ", m->n, " frames, ");
  tplvm__sum_line(sb, "", m->d, " data dimensions, ");
  tplvm__sum_line(sb, "", m->q, " latent dimensions\n");
  tplvm__sb_put(sb, "  data: ");
  tplvm__sb_put(sb, centred ? "centred" : "not centred");
  tplvm__sb_put(sb, m->scale_data ? ", each channel divided by its std\n"
                    : scaled      ? ", divided by a power of two (far from unit scale)\n"
                                  : "\n");
  tplvm__sb_put(sb, "  pose kernel: ");
  tplvm__sum_kernel(sb, &m->kernel, m->kernel.n_nodes - 1, 0);
  tplvm__sb_put(sb, "\n  objective: D/2 ln|K| + 1/2 tr(K^-1 Y Y^T)");
  if (m->hyper_prior) tplvm__sb_put(sb, " + sum ln theta");
  if (m->lambda > 0.0) {
    tplvm__sb_put(sb, " + lambda/2 |X|^2 (lambda ");
    tplvm__sb_g(sb, m->lambda, 6);
    tplvm__sb_put(sb, ")");
  }
  if (m->ll_k) tplvm__sb_put(sb, " + LL prior");
  if (m->n_act) tplvm__sb_put(sb, " + L_dyn");
  if (m->constants) tplvm__sb_put(sb, " + constants");
  tplvm__sb_put(sb, "\n");
  if (m->sp_type) {
    static const char *const names[] = {"", "DTC", "FITC", "VFE (Titsias)"};
    tplvm__sb_put(sb, "  sparse: ");
    tplvm__sb_put(sb, names[m->sp_type]);
    tplvm__sum_line(sb, ", pose GP on ", m->sp_m, " inducing inputs");
    if (m->n_act && m->dz_off[m->n_act]) tplvm__sb_put(sb, ", dynamics on theirs (below)");
    tplvm__sb_put(sb, m->sp_fix ? ", fixed" : ", learnt");
    tplvm__sb_put(sb, ", jitter ");
    tplvm__sb_g(sb, m->sp_jit, 6);
    tplvm__sb_put(sb, "\n");
  }
  if (m->n_act) {
    tplvm__sum_line(sb, "  dynamics: ", m->n_act, m->n_act == 1 ? " activity, " : " activities, ");
    tplvm__sum_line(sb, "", m->n_seq, m->n_seq == 1 ? " sequence, " : " sequences, ");
    tplvm__sb_put(sb, m->diff ? "of differences x_t+1 - x_t" : "of positions x_t+1");
    tplvm__sb_put(sb, m->fix_dyn ? ", hyperparameters fixed" : ", hyperparameters learnt");
    if (m->dyn_w != 1.0) tplvm__sb_put(sb, ", balanced (weight D/Q)");
    if (m->dyn_floor > 0.0 && !m->fix_dyn) {
      tplvm__sb_put(sb, ", noise floor ");
      tplvm__sb_g(sb, m->dyn_floor, 6);
    }
    tplvm__sb_put(sb,
                  m->first_prior ? ", unit prior on first frames\n" : ", no first-frame prior\n");
    for (a = 0; a < m->n_act; ++a) {
      tplvm__sum_line(sb, "    activity ", a, ": ");
      tplvm__sum_line(sb, "", m->act_off[a + 1] - m->act_off[a], " pairs, ");
      if (m->dz_m[a]) tplvm__sum_line(sb, "", m->dz_m[a], " inducing inputs, ");
      tplvm__sum_kernel(sb, &m->dkern[a], m->dkern[a].n_nodes - 1, 0);
      tplvm__sb_put(sb, "\n");
    }
  }
  if (m->ll_k) {
    tplvm__sum_line(sb, "  locally linear prior (Eq. 5): ", m->ll_k, " neighbours, 1/sigma^2 ");
    tplvm__sb_g(sb, m->ll_inv_s2, 6);
    tplvm__sb_put(sb, ", on latent dimensions");
    for (c = 0; c < m->q; ++c)
      if (m->ll_on[c]) tplvm__sum_line(sb, " ", c, "");
    tplvm__sb_put(sb, "\n");
  }
  if (m->n_bc) {
    tplvm__sb_put(sb, "  back-constraints (Eq. 3):");
    for (c = 0, any = 0; c < m->q; ++c) {
      if (m->bc_slot[c] < 0) continue;
      tplvm__sum_line(sb, any++ ? "; " : " ", c,
                      m->bc_phase[c] == TPLVM_PHASE_COS   ? " cos of the phase"
                      : m->bc_phase[c] == TPLVM_PHASE_SIN ? " sin of the phase"
                                                          : " a kernel matrix");
    }
    if (m->n_ph) {
      tplvm__sb_put(sb, "; the phase learnt, gamma ");
      tplvm__sb_g(sb, m->ph_gamma, 6);
    }
    if (m->bc_s < m->n) tplvm__sum_line(sb, "; matrices of ", m->bc_s, " columns");
    tplvm__sb_put(sb, "\n");
  }
}

TPLVM_DEF tplvm_result tplvm_gplvm_summary(const tplvm_gplvm *m, char *buf, size_t cap,
                                           size_t *size) {
  tplvm__sb sb;
  if (!m || !size)
    return TPLVM__FAIL(TPLVM__CTX(m), TPLVM_ERR_NULL_ARGUMENT, "gplvm_summary: m or size NULL");
  sb.buf = NULL;
  sb.cap = 0;
  sb.len = 0;
  tplvm__summary_text(m, &sb);
  *size = sb.len;
  if (!buf) return TPLVM_OK;
  if (cap < sb.len + 1)
    return TPLVM__FAIL(TPLVM__CTX(m), TPLVM_ERR_BUFFER_TOO_SMALL,
                       "gplvm_summary: cap < sb.len + 1");
  sb.buf = buf;
  sb.cap = cap;
  sb.len = 0;
  tplvm__summary_text(m, &sb);
  buf[sb.len] = 0;
  return TPLVM_OK;
}

TPLVM_DEF tplvm_result tplvm_gplvm_predict(const tplvm_gplvm *m, int count, const tplvm_real *xs,
                                           size_t ldxs, tplvm_real *mean, size_t ldmean,
                                           tplvm_real *var, int include_noise) {
  int n, d, q, b, i, j, c, start, lad;
  tplvm__kplan plan;
  tplvm__la la;
  double *scr, *kst, *xst, *ks, *mb, *smean, *svar, *ks2;
  size_t kscr;
  tplvm_result r;
  if (!m) return TPLVM__FAIL(TPLVM__CTX(m), TPLVM_ERR_NULL_ARGUMENT, "gplvm_predict: m NULL");
  n = m->n;
  d = m->d;
  q = m->q;
  if ((r = tplvm__check_points(&m->ctx, count, q, xs, ldxs, "gplvm_predict: xs")) < 0) return r;
  if (!mean && !var) return TPLVM__FAIL(&m->ctx, TPLVM_ERR_NULL_ARGUMENT, "predict: no output");
  if (mean && ldmean < (size_t)d)
    return TPLVM__FAIL(&m->ctx, TPLVM_ERR_INVALID_STRIDE, "predict: ldmean");
  if (!tplvm__flag_ok(include_noise))
    return TPLVM__FAIL(&m->ctx, TPLVM_ERR_INVALID_FLAG, "predict: include_noise");
  b = count < 64 ? count : 64;
  n = m->pb_n; /* the posterior's basis: the N points, or the inducing inputs */
  lad = TPLVM__MAX(TPLVM__MAX(n, d), b); /* packing buffers cover every dimension used */
  kscr = tplvm__kernel_scratch(&m->kernel);
  if (!tplvm__size_ok((size_t)count, (size_t)d + 1, 2))
    return TPLVM__FAIL(TPLVM__CTX(m), TPLVM_ERR_INVALID_SIZE, "gplvm_predict: count too large");
  /* the results are staged (count x d means, count variances) and handed out only when all
     are finite, so a failure leaves the caller's arrays untouched */
  scr = (double *)tplvm__alloc(
      &m->ctx,
      ((size_t)n * b + (size_t)q * b + kscr * b + (size_t)b * d + b + tplvm__la_work_size(lad) +
       (size_t)count * ((mean ? d : 0) + (var ? 1 : 0)) + (m->sp_m ? (size_t)n * b : 0u)) *
              sizeof(double) +
          64u);
  if (!scr) return TPLVM__FAIL(&m->ctx, TPLVM_ERR_OUT_OF_MEMORY, "predict: scratch");
  la.backend = m->la.backend;
  la.work = tplvm__align64(scr); /* the model is const here: its own buffers stay untouched */
  la.dim = lad;
  la.nws = 1; /* one workspace of its own: serial */
  la.par = NULL;
  kst = la.work + tplvm__la_work_size(lad);
  xst = kst + (size_t)n * b;
  ks = xst + (size_t)q * b;
  mb = ks + kscr * b;
  smean = mb + (size_t)b * d + b;
  svar = smean + (mean ? (size_t)count * d : 0);
  ks2 = svar + (var ? (size_t)count : 0);
  tplvm__kernel_plan(&m->kernel, &plan);
  for (start = 0; start < count; start += b) {
    int bb = count - start < b ? count - start : b;
    const double *xb = xs + (size_t)start * ldxs;
    double *vb = mb + (size_t)bb * d;
    tplvm__transpose(bb, q, xb, ldxs, xst, (size_t)bb);
    /* k* for the block: n x bb, rows over training points */
    tplvm__kernel_cross_rows(&m->kernel, &plan, n, bb, q, m->sp_m ? m->z : m->x, (size_t)q, xst,
                             kst, (size_t)bb, ks);
    if (mean) {
      tplvm__la_gemm(&la, 1, 0, bb, d, n, 1.0, kst, (size_t)bb, m->post_alpha, (size_t)d, 0.0, mb,
                     (size_t)d);
      for (i = 0; i < bb; ++i)
        for (c = 0; c < d; ++c)
          smean[(size_t)(start + i) * d + c] = mb[(size_t)i * d + c] * m->scale[c] + m->mean[c];
    }
    if (var) {
      tplvm__kernel_diag(&m->kernel, &plan, bb, q, xb, ldxs, include_noise, vb);
      tplvm__la_trsm(&la, 0, n, bb, m->post_l, (size_t)n, kst, (size_t)bb);
      for (i = 0; i < n; ++i)
        for (j = 0; j < bb; ++j) vb[j] -= kst[(size_t)i * bb + j] * kst[(size_t)i * bb + j];
      if (m->sp_m) { /* the sparse form gives back k*^T A_u^-1 k* = |L_A^-1 L_uu^-1 k*|^2 */
        memcpy(ks2, kst, (size_t)n * bb * sizeof(double));
        tplvm__la_trsm(&la, 0, n, bb, m->post_la, (size_t)n, ks2, (size_t)bb);
        for (i = 0; i < n; ++i)
          for (j = 0; j < bb; ++j) vb[j] += ks2[(size_t)i * bb + j] * ks2[(size_t)i * bb + j];
      }
      for (j = 0; j < bb; ++j) svar[start + j] = vb[j] > 0.0 ? vb[j] : 0.0;
    }
  }
  if ((mean && !tplvm__all_finite(smean, (size_t)count * d)) ||
      (var && !tplvm__all_finite(svar, (size_t)count))) {
    tplvm__free(&m->ctx, scr);
    return TPLVM__FAIL(&m->ctx, TPLVM_ERR_NOT_FINITE, "predict: a mean or variance overflows");
  }
  if (mean)
    for (i = 0; i < count; ++i)
      memcpy(mean + (size_t)i * ldmean, smean + (size_t)i * d, (size_t)d * sizeof(double));
  if (var) memcpy(var, svar, (size_t)count * sizeof(double));
  tplvm__free(&m->ctx, scr);
  return TPLVM_OK;
}

/* ---- model files ----
     "TPLVMMD\0", u32 version (1), sections, u64 checksum
     MODL  n, d, q, flags (scale_data, hyper prior, constants), lambda, the pose kernel, the
           normalised data Y (n x d), its mean and scale, then the packed parameters
     DYNM  sequences (length, activity), activities, differences, fixed, balanced, and every
           activity's dynamics kernel; from version 2 the noise floor (f64, 0: none; a
           version-1 file has none, as its models were fitted without) and the first-frame
           prior flag (i32; version 1: on)
     LLPR  K, 1/sigma^2, per latent dimension a flag, then its neighbours and weights
     BCON  per latent dimension its kind (free, kernel matrix, cos or sin phase), the phase
           gamma, from version 3 the matrices' columns s (i32), then each kernel matrix (n x s;
           before version 3, n x n); version 3 is written for sparse models and s < n
     SPRS  (version 3, written only for sparse models) type, m, dyn_m, fix_inducing, the
           jitter in use (f64, 0: none), the pose GP's inducing inputs (m x q), then the count
           of the activities' inducing inputs and those (count x q)
   Loading rebuilds the model through tplvm_gplvm_create (which checks every part again), puts
   back the stored data, normalisation and kernels bit for bit, then the packed parameters. */
#define TPLVM__MD_VERSION 3u
static const unsigned char tplvm__md_magic[8] = {'T', 'P', 'L', 'V', 'M', 'M', 'D', 0};
#define TPLVM__SEC_MODL TPLVM__TAG('M', 'O', 'D', 'L')
#define TPLVM__SEC_DYNM TPLVM__TAG('D', 'Y', 'N', 'M')
#define TPLVM__SEC_LLPR TPLVM__TAG('L', 'L', 'P', 'R')
#define TPLVM__SEC_BCON TPLVM__TAG('B', 'C', 'O', 'N')
#define TPLVM__SEC_SPRS TPLVM__TAG('S', 'P', 'R', 'S')

/* What a model file holds, with its arrays in one block (reading) or in the model (writing). */
typedef struct tplvm__mimg {
  int n, d, q, scale_data, hyper_prior, constants, np;
  double lambda;
  tplvm_kernel kernel;
  double *y, *mean, *scale, *params;
  int n_seq, n_act, diff, fix_dyn, balanced;
  unsigned version; /* of the file being read (writing: the current one) */
  double dyn_floor; /* 0: none */
  int first_prior;  /* version 1: always 1 */
  int *seq_len, *seq_act;
  tplvm_kernel dkern[TPLVM_MAX_ACTIVITIES];
  int ll_k, n_ll;
  double ll_inv_s2;
  unsigned char ll_on[TPLVM_MAX_LATENT];
  int *ll_nbr;
  double *ll_w; /* n_ll x n x ll_k, the dimensions with the prior in order */
  int n_bcm;    /* dimensions back-constrained by a kernel matrix */
  unsigned char bc_kind[TPLVM_MAX_LATENT]; /* 0 free, 1 matrix, 1 + TPLVM_PHASE_COS/SIN */
  double ph_gamma;
  double *bc_k;                            /* n_bcm x n x bc_s */
  int bc_s;                                /* their columns (version 3; before: n) */
  int sp_type, sp_m, sp_dm, sp_fix, sp_nd; /* sparse: sp_nd the activities' inducing inputs */
  double sp_jit;
  double *sp_z, *sp_dz; /* sp_m x q, sp_nd x q */
  double *block;
} tplvm__mimg;

static void tplvm__md_io_core(tplvm__io *io, void *obj) {
  tplvm__mimg *g = (tplvm__mimg *)obj;
  tplvm__io_int(io, &g->n, 2, 1 << 24);
  tplvm__io_int(io, &g->d, 1, 1 << 20);
  tplvm__io_int(io, &g->q, 1, TPLVM_MAX_LATENT);
  tplvm__io_int(io, &g->scale_data, 0, 1);
  tplvm__io_int(io, &g->hyper_prior, 0, 1);
  tplvm__io_int(io, &g->constants, 0, 1);
  tplvm__io_real(io, &g->lambda, 0.0, DBL_MAX);
  tplvm__io_kernel(io, &g->kernel);
  tplvm__io_int(io, &g->np, 1, 0x7FFFFFFF);
  if (io->err != TPLVM_OK) return;
  if (io->reading && (g->q > g->d || (size_t)g->np < (size_t)g->n * g->q)) {
    tplvm__io_bad(io, TPLVM_ERR_CORRUPT);
    return;
  }
  tplvm__io_f64s(io, g->y, (size_t)g->n * g->d, 1);
  tplvm__io_f64s(io, g->mean, (size_t)g->d, 1);
  tplvm__io_f64s(io, g->scale, (size_t)g->d, 1);
  tplvm__io_f64s(io, g->params, (size_t)g->np, 1);
}

static void tplvm__md_io_dyn(tplvm__io *io, void *obj) {
  tplvm__mimg *g = (tplvm__mimg *)obj;
  int a;
  tplvm__io_int(io, &g->n_seq, 1, g->n / 2);
  tplvm__io_int(io, &g->n_act, 1, TPLVM_MAX_ACTIVITIES);
  tplvm__io_int(io, &g->diff, 0, 1);
  tplvm__io_int(io, &g->fix_dyn, 0, 1);
  tplvm__io_int(io, &g->balanced, 0, 1);
  if (io->err != TPLVM_OK) return;
  tplvm__io_ints(io, g->seq_len, (size_t)g->n_seq, 2, g->n);
  tplvm__io_ints(io, g->seq_act, (size_t)g->n_seq, 0, g->n_act - 1);
  for (a = 0; a < g->n_act; ++a) tplvm__io_kernel(io, &g->dkern[a]);
  if (io->reading) g->first_prior = 1; /* version 1 */
  if (g->version >= 2) {
    tplvm__io_real(io, &g->dyn_floor, 0.0, DBL_MAX);
    tplvm__io_int(io, &g->first_prior, 0, 1);
  }
}

static void tplvm__md_io_ll(tplvm__io *io, void *obj) {
  tplvm__mimg *g = (tplvm__mimg *)obj;
  int c;
  tplvm__io_int(io, &g->ll_k, 1, g->n - 1);
  tplvm__io_real(io, &g->ll_inv_s2, DBL_MIN, DBL_MAX);
  tplvm__io_small(io, g->ll_on, (size_t)g->q, 1);
  if (io->err != TPLVM_OK) return;
  for (g->n_ll = 0, c = 0; c < g->q; ++c) g->n_ll += g->ll_on[c];
  tplvm__io_ints(io, g->ll_nbr, (size_t)g->n_ll * g->n * g->ll_k, 0, g->n - 1);
  tplvm__io_f64s(io, g->ll_w, (size_t)g->n_ll * g->n * g->ll_k, 1);
}

static void tplvm__md_io_bc(tplvm__io *io, void *obj) {
  tplvm__mimg *g = (tplvm__mimg *)obj;
  int c;
  tplvm__io_small(io, g->bc_kind, (size_t)g->q, 1 + TPLVM_PHASE_SIN);
  tplvm__io_real(io, &g->ph_gamma, 0.0, DBL_MAX);
  if (io->reading) g->bc_s = g->n;
  if (g->version >= 3) tplvm__io_int(io, &g->bc_s, 1, g->n);
  if (io->err != TPLVM_OK) return;
  for (g->n_bcm = 0, c = 0; c < g->q; ++c) g->n_bcm += g->bc_kind[c] == 1;
  tplvm__io_f64s(io, g->bc_k, (size_t)g->n_bcm * g->n * g->bc_s, 1);
}

static void tplvm__md_io_sparse(tplvm__io *io, void *obj) {
  tplvm__mimg *g = (tplvm__mimg *)obj;
  tplvm__io_int(io, &g->sp_type, TPLVM_SPARSE_DTC, TPLVM_SPARSE_TYPE_COUNT - 1);
  tplvm__io_int(io, &g->sp_m, 0, g->n);
  tplvm__io_int(io, &g->sp_dm, 0, g->n);
  tplvm__io_int(io, &g->sp_fix, 0, 1);
  tplvm__io_real(io, &g->sp_jit, 0.0, DBL_MAX);
  if (io->err != TPLVM_OK) return;
  tplvm__io_f64s(io, g->sp_z, (size_t)g->sp_m * g->q, 1);
  tplvm__io_int(io, &g->sp_nd, 0, g->n);
  if (io->err != TPLVM_OK) return;
  tplvm__io_f64s(io, g->sp_dz, (size_t)g->sp_nd * g->q, 1);
}

/* The image of a model for writing: sizes and pointers into the model's own arrays (the
   tables with holes, the LL rows of unused dimensions and the back-constraint slots, are
   packed by the writer functions below). */
static void tplvm__md_image(const tplvm_gplvm *m, tplvm__mimg *g, double *params) {
  int c;
  memset(g, 0, sizeof *g);
  g->version = TPLVM__MD_VERSION;
  g->n = m->n;
  g->d = m->d;
  g->q = m->q;
  g->scale_data = m->scale_data;
  g->hyper_prior = m->hyper_prior;
  g->constants = m->constants;
  g->lambda = m->lambda;
  g->kernel = m->kernel;
  g->y = m->y;
  g->mean = m->mean;
  g->scale = m->scale;
  g->np = tplvm_gplvm_num_params(m);
  g->params = params;
  if (m->n_act) {
    g->n_seq = m->n_seq;
    g->n_act = m->n_act;
    g->diff = m->diff;
    g->fix_dyn = m->fix_dyn;
    g->balanced = m->dyn_w != 1.0;
    g->dyn_floor = m->dyn_floor;
    g->first_prior = m->first_prior;
    g->seq_len = m->seq_len;
    g->seq_act = m->seq_act;
    memcpy(g->dkern, m->dkern, sizeof g->dkern);
  }
  if (m->ll_k) {
    g->ll_k = m->ll_k;
    g->ll_inv_s2 = m->ll_inv_s2;
    for (c = 0; c < m->q; ++c) g->ll_on[c] = m->ll_on[c];
  }
  for (c = 0; c < m->q && m->n_bc; ++c)
    g->bc_kind[c] = (unsigned char)(m->bc_slot[c] < 0 ? 0
                                    : m->bc_phase[c]  ? 1 + m->bc_phase[c]
                                                      : 1);
  g->ph_gamma = m->ph_gamma;
  g->bc_s = m->n_bc ? m->bc_s : m->n;
  g->version = m->sp_type || g->bc_s < m->n ? TPLVM__MD_VERSION : 2u; /* what needs 3 */
  if (m->sp_type) {
    g->sp_type = m->sp_type;
    g->sp_m = m->sp_m;
    g->sp_dm = 0;
    for (c = 0; c < m->n_act; ++c) g->sp_dm = m->dz_m[c] > g->sp_dm ? m->dz_m[c] : g->sp_dm;
    g->sp_fix = m->sp_fix;
    g->sp_jit = m->sp_jit;
    g->sp_z = m->z;
    g->sp_nd = m->n_act ? m->dz_off[m->n_act] : 0;
    g->sp_dz = m->dz;
  }
}

typedef struct tplvm__md_src {
  const tplvm_gplvm *m;
  tplvm__mimg g;
} tplvm__md_src;

/* The LL and BC sections from the model's tables: a dimension's rows where the file has them
   one after another. */
static void tplvm__md_put_ll(tplvm__io *io, void *obj) {
  tplvm__md_src *s = (tplvm__md_src *)obj;
  const tplvm_gplvm *m = s->m;
  size_t nk = (size_t)m->n * m->ll_k;
  int c;
  tplvm__io_int(io, &s->g.ll_k, 1, m->n - 1);
  tplvm__io_real(io, &s->g.ll_inv_s2, DBL_MIN, DBL_MAX);
  tplvm__io_small(io, s->g.ll_on, (size_t)m->q, 1);
  for (c = 0; c < m->q; ++c)
    if (m->ll_on[c]) tplvm__io_ints(io, m->ll_nbr + c * nk, nk, 0, m->n - 1);
  for (c = 0; c < m->q; ++c)
    if (m->ll_on[c]) tplvm__io_f64s(io, m->ll_w + c * nk, nk, 1);
}
static void tplvm__md_put_bc(tplvm__io *io, void *obj) {
  tplvm__md_src *s = (tplvm__md_src *)obj;
  const tplvm_gplvm *m = s->m;
  size_t nn = (size_t)m->n * m->bc_s;
  int c;
  tplvm__io_small(io, s->g.bc_kind, (size_t)m->q, 1 + TPLVM_PHASE_SIN);
  tplvm__io_real(io, &s->g.ph_gamma, 0.0, DBL_MAX);
  if (s->g.version >= 3) tplvm__io_int(io, &s->g.bc_s, 1, m->n);
  for (c = 0; c < m->q; ++c)
    if (s->g.bc_kind[c] == 1) tplvm__io_f64s(io, m->bc_k + (size_t)m->bc_slot[c] * nn, nn, 1);
}
static void tplvm__md_put_core(tplvm__io *io, void *obj) {
  tplvm__md_io_core(io, &((tplvm__md_src *)obj)->g);
}
static void tplvm__md_put_dyn(tplvm__io *io, void *obj) {
  tplvm__md_io_dyn(io, &((tplvm__md_src *)obj)->g);
}
static void tplvm__md_put_sparse(tplvm__io *io, void *obj) {
  tplvm__md_io_sparse(io, &((tplvm__md_src *)obj)->g);
}

static void tplvm__md_write(tplvm__io *io, const void *obj) {
  tplvm__md_src *s = (tplvm__md_src *)(uintptr_t)obj;
  tplvm__io_put_head(io, tplvm__md_magic, s->g.version);
  tplvm__io_put_section(io, TPLVM__SEC_MODL, tplvm__md_put_core, s);
  if (s->m->n_act) tplvm__io_put_section(io, TPLVM__SEC_DYNM, tplvm__md_put_dyn, s);
  if (s->m->ll_k) tplvm__io_put_section(io, TPLVM__SEC_LLPR, tplvm__md_put_ll, s);
  if (s->m->n_bc) tplvm__io_put_section(io, TPLVM__SEC_BCON, tplvm__md_put_bc, s);
  if (s->m->sp_type) tplvm__io_put_section(io, TPLVM__SEC_SPRS, tplvm__md_put_sparse, s);
  tplvm__io_put_checksum(io);
}

/* The packed parameters for writing, from the model's allocator (freed by the caller). */
static tplvm_result tplvm__md_source(const tplvm_gplvm *m, tplvm__md_src *s) {
  double *p = (double *)tplvm__alloc(&m->ctx, (size_t)tplvm_gplvm_num_params(m) * sizeof(double));
  if (!p) return TPLVM__FAIL(&m->ctx, TPLVM_ERR_OUT_OF_MEMORY, "gplvm save: parameters");
  tplvm_gplvm_get_params(m, p);
  s->m = m;
  tplvm__md_image(m, &s->g, p);
  return TPLVM_OK;
}

TPLVM_DEF tplvm_result tplvm_gplvm_save(const tplvm_gplvm *m, void *buf, size_t cap, size_t *size) {
  tplvm__md_src s;
  tplvm_result r;
  if (!m || !size)
    return TPLVM__FAIL(TPLVM__CTX(m), TPLVM_ERR_NULL_ARGUMENT, "gplvm_save: m or size NULL");
  if ((r = tplvm__md_source(m, &s)) < 0) return r;
  r = tplvm__io_save(tplvm__md_write, &s, buf, cap, size);
  tplvm__free(&m->ctx, s.g.params);
  return r < 0 ? TPLVM__FAIL(&m->ctx, r, "gplvm save: buffer") : r;
}

/* Arrays of an image whose sizes the dry pass read, in one block. */
static size_t tplvm__md_layout(tplvm__mimg *g, double *base) {
  size_t n = (size_t)g->n, d = (size_t)g->d, nk = (size_t)g->n_ll * n * g->ll_k;
  tplvm__carve c;
  c.base = base;
  c.at = 0;
  g->y = tplvm__take(&c, n * d);
  g->mean = tplvm__take(&c, d);
  g->scale = tplvm__take(&c, d);
  g->params = tplvm__take(&c, (size_t)g->np);
  g->ll_w = tplvm__take(&c, nk);
  g->bc_k = tplvm__take(&c, (size_t)g->n_bcm * n * (size_t)g->bc_s);
  g->sp_z = tplvm__take(&c, (size_t)g->sp_m * g->q);
  g->sp_dz = tplvm__take(&c, (size_t)g->sp_nd * g->q);
  g->seq_len = tplvm__take_ints(&c, (size_t)g->n_seq);
  g->seq_act = tplvm__take_ints(&c, (size_t)g->n_seq);
  g->ll_nbr = tplvm__take_ints(&c, nk);
  return c.at;
}

static tplvm_result tplvm__md_alloc(const tplvm_context *ctx, tplvm__mimg *g) {
  g->block = (double *)tplvm__alloc(ctx, tplvm__md_layout(g, NULL) * sizeof(double));
  if (!g->block) return TPLVM_ERR_OUT_OF_MEMORY;
  tplvm__md_layout(g, g->block);
  return TPLVM_OK;
}

/* The model an image describes: create it from a description built from the image, then put
   back the stored data, normalisation, kernels and parameters. */
static tplvm_result tplvm__md_build(const tplvm_context *ctx, const tplvm__mimg *g,
                                    tplvm_gplvm **out) {
  tplvm_gplvm_desc desc;
  const int *nbr[TPLVM_MAX_LATENT];
  const double *wts[TPLVM_MAX_LATENT], *bck[TPLVM_MAX_LATENT];
  int phase[TPLVM_MAX_LATENT], c, a, k = 0, kb = 0, any_phase = 0;
  size_t n = (size_t)g->n, nk = n * (size_t)g->ll_k;
  tplvm_gplvm *m;
  tplvm_result r;
  double *xinit;
  memset(&desc, 0, sizeof desc);
  desc.n = g->n;
  desc.d = g->d;
  desc.q = g->q;
  desc.y = g->y;
  desc.kernel = &g->kernel;
  desc.x_prior_precision = g->lambda;
  desc.scale_data = 0; /* the stored data is normalised already; scale restored below */
  desc.no_hyper_prior = !g->hyper_prior;
  desc.include_constants = g->constants;
  if (g->n_seq) {
    for (a = 1; a < g->n_act; ++a) /* one structure for every activity (create's rule) */
      if (g->dkern[a].n_nodes != g->dkern[0].n_nodes ||
          g->dkern[a].n_params != g->dkern[0].n_params ||
          memcmp(g->dkern[a].node, g->dkern[0].node,
                 (size_t)g->dkern[0].n_nodes * sizeof(tplvm_kernel_node)))
        return TPLVM_ERR_CORRUPT;
    desc.dynamics.n_sequences = g->n_seq;
    desc.dynamics.seq_length = g->seq_len;
    desc.dynamics.seq_activity = g->seq_act;
    desc.dynamics.n_activities = g->n_act;
    desc.dynamics.kernel = &g->dkern[0];
    desc.dynamics.differences = g->diff;
    desc.dynamics.fix_hyperparameters = g->fix_dyn;
    desc.dynamics.balanced = g->balanced;
    desc.dynamics.noise_floor = g->dyn_floor > 0.0 ? g->dyn_floor : -1.0;
    desc.dynamics.no_first_prior = !g->first_prior;
  }
  if (g->ll_k) {
    for (c = 0; c < g->q; ++c) {
      nbr[c] = g->ll_on[c] ? g->ll_nbr + (size_t)k * nk : NULL;
      wts[c] = g->ll_on[c] ? g->ll_w + (size_t)k * nk : NULL;
      k += g->ll_on[c];
    }
    desc.ll_nbr = nbr;
    desc.ll_w = wts;
    desc.ll_k = g->ll_k;
    desc.ll_sigma2 = 1.0 / g->ll_inv_s2;
  }
  for (c = 0; c < g->q; ++c) {
    bck[c] = g->bc_kind[c] == 1 ? g->bc_k + (size_t)kb++ * n * (size_t)g->bc_s : NULL;
    phase[c] = g->bc_kind[c] > 1 ? g->bc_kind[c] - 1 : TPLVM_PHASE_NONE;
    any_phase |= phase[c];
  }
  if (kb) desc.bc_k = bck;
  if (kb && g->bc_s < g->n) desc.bc_cols = g->bc_s;
  if (any_phase) { /* the phases are the packed vector's last n entries */
    if ((size_t)g->np < n * (size_t)g->q + n) return TPLVM_ERR_CORRUPT;
    desc.bc_phase = phase;
    desc.phase = g->params + g->np - g->n;
    desc.n_phase = g->n;
    desc.phase_gamma = g->ph_gamma;
  }
  if (g->sp_type) {
    desc.sparse.type = (tplvm_sparse_type)g->sp_type;
    desc.sparse.m = g->sp_m;
    desc.sparse.z = g->sp_m ? g->sp_z : NULL;
    desc.sparse.dyn_m = g->sp_dm;
    desc.sparse.fix_inducing = g->sp_fix;
    desc.sparse.jitter = g->sp_jit > 0.0 ? g->sp_jit : -1.0;
  }
  /* the latent positions the parameters stand for start the model (no PCA) */
  xinit = (double *)tplvm__alloc(ctx, n * (size_t)g->q * sizeof(double));
  if (!xinit) return TPLVM_ERR_OUT_OF_MEMORY;
  memcpy(xinit, g->params, n * (size_t)g->q * sizeof(double));
  desc.x_init = xinit;
  r = tplvm_gplvm_create(ctx, &desc, &m);
  tplvm__free(ctx, xinit);
  if (r < 0) return r == TPLVM_ERR_OUT_OF_MEMORY ? r : TPLVM_ERR_CORRUPT;
  if (tplvm_gplvm_num_params(m) != g->np || (m->n_act ? m->dz_off[m->n_act] : 0) != g->sp_nd) {
    tplvm_gplvm_destroy(m);
    return TPLVM_ERR_CORRUPT;
  }
  if (g->sp_nd) memcpy(m->dz, g->sp_dz, (size_t)g->sp_nd * g->q * sizeof(double));
  memcpy(m->y, g->y, n * (size_t)g->d * sizeof(double));
  memcpy(m->mean, g->mean, (size_t)g->d * sizeof(double));
  memcpy(m->scale, g->scale, (size_t)g->d * sizeof(double));
  m->scale_data = g->scale_data;
  if (g->ll_k) m->ll_inv_s2 = g->ll_inv_s2;
  m->kernel = g->kernel;
  for (a = 0; a < m->n_act; ++a) m->dkern[a] = g->dkern[a];
  if ((r = tplvm_gplvm_set_params(m, g->params)) < 0) {
    tplvm_gplvm_destroy(m);
    return r == TPLVM_ERR_OUT_OF_MEMORY ? r : TPLVM_ERR_CORRUPT;
  }
  *out = m;
  return TPLVM_OK;
}

static const unsigned tplvm__md_tags[5] = {TPLVM__SEC_MODL, TPLVM__SEC_DYNM, TPLVM__SEC_LLPR,
                                           TPLVM__SEC_BCON, TPLVM__SEC_SPRS};
static const tplvm__io_body tplvm__md_body[5] = {
    tplvm__md_io_core, tplvm__md_io_dyn, tplvm__md_io_ll, tplvm__md_io_bc, tplvm__md_io_sparse};

/* Header, sections and the dry pass over them into g (nothing allocated). */
static tplvm_result tplvm__md_dry(const tplvm_context *ctx, const void *buf, size_t size,
                                  tplvm__mimg *g, tplvm__io *sec, int *have) {
  tplvm__io io;
  unsigned ver = 0;
  int k;
  tplvm_result r;
  if ((r = tplvm__io_open(&io, buf, size, tplvm__md_magic, TPLVM__MD_VERSION, 1, &ver)) < 0)
    return TPLVM__FAIL(ctx, r, "gplvm load: header");
  if ((r = tplvm__io_sections(&io, tplvm__md_tags, 5, sec, have)) < 0)
    return TPLVM__FAIL(ctx, r, "gplvm load: sections (MODL first, each once)");
  if (have[4] && ver < 3) return TPLVM__FAIL(ctx, TPLVM_ERR_CORRUPT, "gplvm load: SPRS before 3");
  memset(g, 0, sizeof *g);
  g->version = ver;
  for (k = 0; k < 5; ++k)
    if (have[k] && (r = tplvm__io_run(&sec[k], tplvm__md_body[k], g)) < 0)
      return TPLVM__FAIL(ctx, r, "gplvm load: layout");
  return TPLVM_OK;
}

TPLVM_DEF tplvm_result tplvm_gplvm_file_info(const void *buf, size_t size, tplvm_model_info *info) {
  tplvm__io sec[5];
  tplvm__mimg g;
  tplvm__gshape s;
  tplvm_gplvm m;
  int have[5] = {0, 0, 0, 0, 0}, c;
  size_t img, work, extra;
  tplvm_result r;
  if (!buf || !info) return TPLVM_ERR_NULL_ARGUMENT;
  if ((r = tplvm__md_dry(NULL, buf, size, &g, sec, have)) < 0) return r;
  memset(&s, 0, sizeof s);
  s.n = (size_t)g.n;
  s.d = (size_t)g.d;
  s.q = (size_t)g.q;
  s.dyn = have[1];
  s.nact = have[1] ? (size_t)g.n_act : 0;
  s.ll_k = have[2] ? (size_t)g.ll_k : 0;
  for (c = 0; have[3] && c < g.q; ++c)
    if (g.bc_kind[c]) {
      s.nbc++;
      if (g.bc_kind[c] > 1) s.nph = s.n;
    }
  s.sp_m = have[4] ? (size_t)g.sp_m : 0;
  s.sp_dm = have[4] ? (size_t)g.sp_dm : 0;
  s.bc_s = have[3] ? (size_t)g.bc_s : s.n;
  info->n = g.n;
  info->d = g.d;
  info->q = g.q;
  info->version = g.version;
  info->n_activities = have[1] ? g.n_act : 0;
  info->n_sequences = have[1] ? g.n_seq : 0;
  info->load_bytes = (size_t)-1;
  /* live at the peak: the image's arrays, the start's copy of X, the model and its block
     (sized as create sizes it), and its integer tables (neighbours, sequences and pairs) */
  if (!tplvm__size_ok(s.n, s.sp_m && (!s.dyn || s.sp_dm) && !s.nbc ? 1u : s.n, 8u + s.nbc) ||
      !tplvm__size_ok(s.n, s.d + s.q * (s.ll_k + 1), 8) ||
      !tplvm__size_ok(s.n, TPLVM__MAX(s.sp_m, s.sp_dm), 8))
    return TPLVM_OK;
  memset(&m, 0, sizeof m);
  img = tplvm__md_layout(&g, NULL);
  work = tplvm__gplvm_layout(&m, &s, NULL);
  extra = s.n * s.q + (s.q * s.n * s.ll_k + 3u * (size_t)g.n_seq + s.n) / 2u + 64u;
  info->load_bytes = (img + work + extra) * sizeof(double) + sizeof(tplvm_gplvm) + 64u;
  return TPLVM_OK;
}

TPLVM_DEF tplvm_result tplvm_gplvm_load(const tplvm_context *ctx, const void *buf, size_t size,
                                        tplvm_gplvm **out) {
  tplvm__io sec[5];
  tplvm__mimg g;
  int have[5] = {0, 0, 0, 0, 0}, k, c;
  tplvm_result r;
  if (!buf || !out) return TPLVM__FAIL(ctx, TPLVM_ERR_NULL_ARGUMENT, "gplvm_load: buf or out NULL");
  if ((r = tplvm__md_dry(ctx, buf, size, &g, sec, have)) < 0) return r;
  if ((r = tplvm__md_alloc(ctx, &g)) < 0) return TPLVM__FAIL(ctx, r, "gplvm load: arrays");
  for (k = 0, r = TPLVM_OK; k < 5 && r == TPLVM_OK; ++k)
    if (have[k]) r = tplvm__io_run(&sec[k], tplvm__md_body[k], &g);
  for (c = 0; c < g.d && r == TPLVM_OK; ++c)
    if (!(g.scale[c] > 0.0)) r = TPLVM_ERR_CORRUPT;
  if (r == TPLVM_OK) r = tplvm__md_build(ctx, &g, out);
  tplvm__free(ctx, g.block);
  return r < 0 ? TPLVM__FAIL(ctx, r, "gplvm load: model") : TPLVM_OK;
}

#ifndef TPLVM_NO_STDIO
TPLVM_DEF tplvm_result tplvm_gplvm_save_file(const tplvm_gplvm *m, const char *path) {
  tplvm__md_src s;
  tplvm_result r;
  if (!m || !path)
    return TPLVM__FAIL(TPLVM__CTX(m), TPLVM_ERR_NULL_ARGUMENT, "gplvm_save_file: m or path NULL");
  if ((r = tplvm__md_source(m, &s)) < 0) return r;
  r = tplvm__io_save_file(&m->ctx, tplvm__md_write, &s, path, "gplvm_save_file: path");
  tplvm__free(&m->ctx, s.g.params);
  return r;
}

static tplvm_result tplvm__gplvm_load_any(const tplvm_context *ctx, const void *buf, size_t len,
                                          void *out) {
  return tplvm_gplvm_load(ctx, buf, len, (tplvm_gplvm **)out);
}

TPLVM_DEF tplvm_result tplvm_gplvm_load_file(const tplvm_context *ctx, const char *path,
                                             tplvm_gplvm **out) {
  if (!path || !out)
    return TPLVM__FAIL(ctx, TPLVM_ERR_NULL_ARGUMENT, "gplvm_load_file: path or out NULL");
  return tplvm__io_load_file(ctx, path, tplvm__gplvm_load_any, out, "gplvm load: read file");
}
#endif

/* ============================================================================================
   >>impl-infer
   ============================================================================================ */

TPLVM_DEF void tplvm_rng_seed(tplvm_rng *rng, unsigned long long seed) {
  if (!rng) return;
  /* splitmix64 of the seed, never zero (xorshift's absorbing state) */
  seed += 0x9E3779B97F4A7C15ull;
  seed = (seed ^ (seed >> 30)) * 0xBF58476D1CE4E5B9ull;
  seed = (seed ^ (seed >> 27)) * 0x94D049BB133111EBull;
  seed ^= seed >> 31;
  rng->state = seed ? seed : 0x2545F4914F6CDD1Dull;
}

TPLVM_DEF tplvm_real tplvm_rng_uniform(tplvm_rng *rng) {
  unsigned long long x;
  if (!rng) return 0.0;
  x = rng->state;
  x ^= x >> 12;
  x ^= x << 25;
  x ^= x >> 27;
  rng->state = x;
  return (double)((x * 0x2545F4914F6CDD1Dull) >> 11) * (1.0 / 9007199254740992.0);
}

TPLVM_DEF tplvm_real tplvm_rng_normal(tplvm_rng *rng) { /* Box-Muller, one of the pair */
  double u = tplvm_rng_uniform(rng), v = tplvm_rng_uniform(rng);
  if (u < 1e-300) u = 1e-300;
  return sqrt(-2.0 * log(u)) * cos(6.283185307179586477 * v);
}

/* Doubles of scratch for one-point dynamics predictions. */
static size_t tplvm__dyn_scratch(const tplvm_gplvm *m) {
  return (2u * TPLVM_KERNEL_MAX_NODES + 7u) * (size_t)m->n;
}

/* Activity a's predictive mean (q) and variance at x, from the stored posterior. */
static void tplvm__dyn_predict_point(const tplvm_gplvm *m, int a, const double *x, double *mean,
                                     double *var, double *scr) {
  int off = m->db_off[a], na, q = m->q, r, c, i;
  const double *xt = m->dpost_xt + (size_t)off * q, *za = m->dpost_a + (size_t)off * q, *l, *l2,
               *ks;
  double kxx, *v = scr + (tplvm__kernel_scratch(&m->dkern[a]) + 1u) * (size_t)m->n;
  tplvm__kplan plan;
  tplvm__krow row;
  l = tplvm__dyn_fac(m, a, &na, &l2);
  if (na == 0) { /* no data: the prior, mean zero (or no change), variance k(x, x) */
    tplvm__kernel_plan(&m->dkern[a], &plan);
    for (c = 0; c < q; ++c) mean[c] = m->diff ? x[c] : 0.0;
    if (var) tplvm__kernel_diag(&m->dkern[a], &plan, 1, q, x, (size_t)q, 1, var);
    return;
  }
  tplvm__kernel_plan(&m->dkern[a], &plan);
  tplvm__krow_init(&m->dkern[a], na, scr, &row);
  row.m = na;
  row.diag = -1;
  tplvm__kernel_row(&m->dkern[a], &plan, q, x, 1, xt, (size_t)na, &row);
  ks = tplvm__krow_root(&m->dkern[a], &row);
  for (c = 0; c < q; ++c) mean[c] = m->diff ? x[c] : 0.0;
  for (r = 0; r < na; ++r)
    for (c = 0; c < q; ++c) mean[c] += ks[r] * za[(size_t)r * q + c];
  if (!var) return;
  /* s^2 = k(x,x) - |L^-1 k*|^2, the white term included (process noise) */
  tplvm__kernel_diag(&m->dkern[a], &plan, 1, q, x, (size_t)q, 1, &kxx);
  for (r = 0; r < na; ++r) {
    const double *lr = l + (size_t)r * na;
    double sacc = ks[r];
    for (i = 0; i < r; ++i) sacc -= lr[i] * v[i];
    v[r] = sacc / lr[r];
    kxx -= v[r] * v[r];
  }
  for (r = 0; l2 && r < na; ++r) { /* sparse: + |L_A^-1 L_uu^-1 k*|^2, in place */
    const double *lr = l2 + (size_t)r * na;
    double sacc = v[r];
    for (i = 0; i < r; ++i) sacc -= lr[i] * v[i];
    v[r] = sacc / lr[r];
    kxx += v[r] * v[r];
  }
  *var = kxx > 1e-300 ? kxx : 1e-300;
}

static tplvm_result tplvm__check_dyn(const tplvm_gplvm *m, const char *what) {
  if (!m) return TPLVM_ERR_NULL_ARGUMENT;
  if (!m->n_act) return TPLVM__FAIL(&m->ctx, TPLVM_ERR_NO_DYNAMICS, what);
  return TPLVM_OK;
}

TPLVM_DEF tplvm_result tplvm_gplvm_dynamics_predict(const tplvm_gplvm *m, int activity, int count,
                                                    const tplvm_real *x, size_t ldx,
                                                    tplvm_real *mean, size_t ldmean,
                                                    tplvm_real *var) {
  double *scr, mu[TPLVM_MAX_LATENT], *mp, vv;
  int i, q;
  tplvm_result r;
  if ((r = tplvm__check_dyn(m, "gplvm_dynamics_predict: model without dynamics")) < 0) return r;
  q = m->q;
  if (activity < 0 || activity >= m->n_act)
    return TPLVM__FAIL(TPLVM__CTX(m), TPLVM_ERR_INVALID_ACTIVITY,
                       "gplvm_dynamics_predict: activity");
  if ((r = tplvm__check_points(&m->ctx, count, q, x, ldx, "gplvm_dynamics_predict: x")) < 0)
    return r;
  if (!mean && !var)
    return TPLVM__FAIL(TPLVM__CTX(m), TPLVM_ERR_NULL_ARGUMENT,
                       "gplvm_dynamics_predict: mean or var NULL");
  if (mean && ldmean < (size_t)q)
    return TPLVM__FAIL(TPLVM__CTX(m), TPLVM_ERR_INVALID_STRIDE,
                       "gplvm_dynamics_predict: ldmean < q");
  scr = (double *)tplvm__alloc(&m->ctx, (tplvm__dyn_scratch(m) + (size_t)q) * sizeof(double));
  if (!scr) return TPLVM__FAIL(&m->ctx, TPLVM_ERR_OUT_OF_MEMORY, "dynamics_predict: scratch");
  mp = mu;
  for (i = 0; i < count; ++i) {
    tplvm__dyn_predict_point(m, activity, x + (size_t)i * ldx, mp, &vv, scr);
    if (mean) memcpy(mean + (size_t)i * ldmean, mp, (size_t)q * sizeof(double));
    if (var) var[i] = vv;
  }
  tplvm__free(&m->ctx, scr);
  return TPLVM_OK;
}

/* Mixture weights from the activities' predictive variances at x (see the API note); also
   returns each activity's mean (M x q) and variance when mu/s2 are given. */
static void tplvm__mixture(const tplvm_gplvm *m, const double *x, double *w, double *mu, double *s2,
                           double *scr) {
  int a, q = m->q;
  for (a = 0; a < m->n_act; ++a) {
    tplvm__kplan plan;
    double v;
    if (mu) tplvm__dyn_predict_point(m, a, x, mu + (size_t)a * q, s2 ? &s2[a] : NULL, scr);
    tplvm__kernel_plan(&m->dkern[a], &plan);
    v = tplvm__sod_var(&m->dkern[a], &plan, q, x, m->mix_xt + (size_t)a * TPLVM__MIX_MAX * q,
                       m->mix_n[a], m->mix_linv + (size_t)a * TPLVM__MIX_PACKED, scr);
    w[a] = -0.5 * q * log(6.283185307179586477 * v); /* log predictive density at the mean */
  }
  tplvm__normalise_log_weights(m->n_act, w);
}

TPLVM_DEF tplvm_result tplvm_gplvm_mixture_weights(const tplvm_gplvm *m, const tplvm_real *x,
                                                   tplvm_real *w) {
  double *scr;
  tplvm_result r;
  if ((r = tplvm__check_dyn(m, "gplvm_mixture_weights: model without dynamics")) < 0) return r;
  if (!x || !w)
    return TPLVM__FAIL(TPLVM__CTX(m), TPLVM_ERR_NULL_ARGUMENT,
                       "gplvm_mixture_weights: x or w NULL");
  if (!tplvm__all_finite(x, (size_t)m->q))
    return TPLVM__FAIL(TPLVM__CTX(m), TPLVM_ERR_NOT_FINITE, "gplvm_mixture_weights: x not finite");
  scr = (double *)tplvm__alloc(
      &m->ctx, (tplvm__dyn_scratch(m) + (size_t)m->n_act * (m->q + 2)) * sizeof(double));
  if (!scr) return TPLVM__FAIL(&m->ctx, TPLVM_ERR_OUT_OF_MEMORY, "mixture_weights: scratch");
  {
    double *mu = scr + tplvm__dyn_scratch(m), *s2 = mu + (size_t)m->n_act * m->q,
           *ww = s2 + m->n_act;
    tplvm__mixture(m, x, ww, mu, s2, scr);
    memcpy(w, ww, (size_t)m->n_act * sizeof(double));
  }
  tplvm__free(&m->ctx, scr);
  return TPLVM_OK;
}

TPLVM_DEF tplvm_result tplvm_gplvm_simulate(const tplvm_gplvm *m, const tplvm_real *x0, int steps,
                                            tplvm_rng *rng, tplvm_real *xs, tplvm_real *weights) {
  double *scr, *mu, *s2, *w;
  int t, a, c, q, na;
  tplvm_result r;
  if ((r = tplvm__check_dyn(m, "gplvm_simulate: model without dynamics")) < 0) return r;
  if (!x0 || !xs)
    return TPLVM__FAIL(TPLVM__CTX(m), TPLVM_ERR_NULL_ARGUMENT, "gplvm_simulate: x0 or xs NULL");
  if (steps < 1)
    return TPLVM__FAIL(TPLVM__CTX(m), TPLVM_ERR_INVALID_SIZE, "gplvm_simulate: steps < 1");
  q = m->q;
  na = m->n_act;
  if (!tplvm__all_finite(x0, (size_t)q))
    return TPLVM__FAIL(TPLVM__CTX(m), TPLVM_ERR_NOT_FINITE, "gplvm_simulate: x0 not finite");
  scr = (double *)tplvm__alloc(&m->ctx,
                               (tplvm__dyn_scratch(m) + (size_t)na * (q + 2)) * sizeof(double));
  if (!scr) return TPLVM__FAIL(&m->ctx, TPLVM_ERR_OUT_OF_MEMORY, "simulate: scratch");
  mu = scr + tplvm__dyn_scratch(m);
  s2 = mu + (size_t)na * q;
  w = s2 + na;
  memcpy(xs, x0, (size_t)q * sizeof(double));
  for (t = 0; t < steps; ++t) {
    const double *xc = xs + (size_t)t * q;
    double *xn = xs + (size_t)(t + 1) * q;
    tplvm__mixture(m, xc, w, mu, rng ? s2 : NULL, scr);
    if (weights) memcpy(weights + (size_t)t * na, w, (size_t)na * sizeof(double));
    if (!rng) {
      for (c = 0; c < q; ++c) {
        double sacc = 0.0;
        for (a = 0; a < na; ++a) sacc += w[a] * mu[(size_t)a * q + c];
        xn[c] = sacc;
      }
    } else {
      double u = tplvm_rng_uniform(rng), cum = 0.0, sd;
      for (a = 0; a < na - 1; ++a) {
        cum += w[a];
        if (u < cum) break;
      }
      sd = sqrt(s2[a]);
      for (c = 0; c < q; ++c) xn[c] = mu[(size_t)a * q + c] + sd * tplvm_rng_normal(rng);
    }
  }
  tplvm__free(&m->ctx, scr);
  return TPLVM_OK;
}

/* ---- inference of new frames ---- */

typedef struct tplvm__inf {
  const tplvm_gplvm *m;
  int T, act;
  const double *y;                           /* T x d normalised, NaN = missing */
  double *row_val, *adj, *ca, *cb, *cw, *dx; /* scratch for one row */
  /* every frame at once: kernel rows (T x n), solves (n x T), weights (T x n), means then
     their adjoints and the gradients in the targets (T x max(d, q) each), and per frame
     k(x,x), s^2, dL/ds^2 */
  double *bk, *bv, *bw, *bmu, *bgz, *bs2;
  double *bv2;  /* T x n: a sparse GP's second solve (NULL when every GP is exact) */
  double *gd;   /* T x q: the dynamics gradient before its balanced weight (infer) */
  tplvm__la la; /* the batch's products, with their own workspace: the model stays const */
  tplvm__kplan pplan, dplan;
} tplvm__inf;

/* The most basis points any GP of the model predicts from: the pose GP's (N, or its inducing
   inputs) and each activity's (pairs, or inducing inputs). Sizes the inference's rows. */
static int tplvm__inf_basis(const tplvm_gplvm *m) {
  int a, b = m->pb_n;
  for (a = 0; a < m->n_act; ++a) b = TPLVM__MAX(b, m->db_off[a + 1] - m->db_off[a]);
  return b;
}

static void tplvm__inf_row(const tplvm__inf *in, tplvm__krow *row) {
  int n = tplvm__inf_basis(in->m);
  row->val = in->row_val;
  row->r2 = in->row_val + (size_t)TPLVM_KERNEL_MAX_NODES * n;
  row->dot = row->r2 + n;
}

/* Sum over frames t < T of -ln N(z_t | mu(x_t), s^2(x_t)) over the observed channels of z_t
   (NaN: missing), for a GP with inputs xt (q x m, ld m), Cholesky factor l (m x m) and
   weights wts = K^-1 Z (m x dw): mu(x) = k*^T wts (+ x when add_x, dw = q), s^2(x) = k(x,x)
   - k*^T K^-1 k* (white noise included). The frames go through the solves and products
   together, so L is read once per evaluation rather than once per frame. Adds the gradient
   in each x_t to gx (T x q) and leaves the gradient in z_t in in->bgz (T x dw; 0 at missing
   channels). */
/* Kernel rows of T points x (T x q) against the inputs xt (q x m, ld m) into in->bk (T x m),
   k(x,x) of each into kxx (optional), and the means K* wts (wts m x dw) into in->bmu (T x dw). */
static void tplvm__gp_means(tplvm__inf *in, const tplvm_kernel *k, const tplvm__kplan *p,
                            const double *x, int T, const double *xt, int m, const double *wts,
                            int dw, double *kxx) {
  int q = in->m->q, t;
  tplvm__krow row;
  tplvm__inf_row(in, &row);
  row.m = m;
  for (t = 0; t < T; ++t) {
    row.diag = -1;
    tplvm__kernel_row(k, p, q, x + (size_t)t * q, 1, xt, (size_t)m, &row);
    memcpy(in->bk + (size_t)t * m, tplvm__krow_root(k, &row), (size_t)m * sizeof(double));
    if (kxx) tplvm__kernel_diag(k, p, 1, q, x + (size_t)t * q, (size_t)q, 1, kxx + t);
  }
  tplvm__la_gemm(&in->la, 0, 0, T, dw, m, 1.0, in->bk, (size_t)m, wts, (size_t)dw, 0.0, in->bmu,
                 (size_t)dw);
}

static double tplvm__gp_nll_batch(tplvm__inf *in, const tplvm_kernel *k, const tplvm__kplan *p,
                                  const double *x, int T, const double *xt, int m, const double *l,
                                  const double *l2, const double *wts, int dw, int add_x,
                                  const double *z, double *gx) {
  int q = in->m->q, t, j, c;
  double f = 0.0, *kxx = in->bs2, *s2 = kxx + T, *gs2 = s2 + T, *gz = in->bgz,
         sdp[TPLVM_MAX_LATENT];
  tplvm__krow row;
  tplvm__gp_means(in, k, p, x, T, xt, m, wts, dw, kxx);
  tplvm__inf_row(in, &row);
  row.m = m;
  for (j = 0; j < m; ++j) /* bv = K*^T, then L^-1 K*^T: s^2 = k(x,x) - its column norms */
    for (t = 0; t < T; ++t) in->bv[(size_t)j * T + t] = in->bk[(size_t)t * m + j];
  tplvm__la_trsm(&in->la, 0, m, T, l, (size_t)m, in->bv, (size_t)T);
  memcpy(s2, kxx, (size_t)T * sizeof(double));
  for (j = 0; j < m; ++j)
    for (t = 0; t < T; ++t) s2[t] -= in->bv[(size_t)j * T + t] * in->bv[(size_t)j * T + t];
  if (l2) { /* sparse: s^2 += |L_A^-1 L^-1 k*|^2; bv2 = A_u^-1 K*^T */
    memcpy(in->bv2, in->bv, (size_t)m * T * sizeof(double));
    tplvm__la_trsm(&in->la, 0, m, T, l2, (size_t)m, in->bv2, (size_t)T);
    for (j = 0; j < m; ++j)
      for (t = 0; t < T; ++t) s2[t] += in->bv2[(size_t)j * T + t] * in->bv2[(size_t)j * T + t];
    tplvm__la_trsm(&in->la, 1, m, T, l2, (size_t)m, in->bv2, (size_t)T);
    tplvm__la_trsm(&in->la, 1, m, T, l, (size_t)m, in->bv2, (size_t)T);
  }
  tplvm__la_trsm(&in->la, 1, m, T, l, (size_t)m, in->bv, (size_t)T); /* K^-1 K*^T */
  if (l2) /* the variance's matrix: K_uu^-1 - A_u^-1 */
    for (j = 0; j < m * T; ++j) in->bv[j] -= in->bv2[j];
  for (t = 0; t < T; ++t) {
    const double *zt = z + (size_t)t * dw, *xq = x + (size_t)t * q;
    double *mu = in->bmu + (size_t)t * dw, *gzt = gz + (size_t)t * dw, rr = 0.0, nobs = 0.0;
    if (!(s2[t] > 1e-300)) s2[t] = 1e-300;
    for (c = 0; c < dw; ++c) {
      double r;
      if (zt[c] != zt[c]) {
        gzt[c] = mu[c] = 0.0;
        continue;
      }
      r = zt[c] - mu[c] - (add_x ? xq[c] : 0.0);
      rr += r * r;
      nobs += 1.0;
      gzt[c] = r / s2[t];
      mu[c] = -gzt[c]; /* now dL/dmu */
    }
    f += 0.5 * rr / s2[t] + 0.5 * nobs * log(s2[t]);
    gs2[t] = -0.5 * rr / (s2[t] * s2[t]) + 0.5 * nobs / s2[t];
  }
  /* dL/dk*_t = wts dL/dmu_t - 2 dL/ds^2_t K^-1 k*_t */
  tplvm__la_gemm(&in->la, 0, 1, T, m, dw, 1.0, in->bmu, (size_t)dw, wts, (size_t)dw, 0.0, in->bw,
                 (size_t)m);
  for (j = 0; j < m; ++j)
    for (t = 0; t < T; ++t) in->bw[(size_t)t * m + j] -= 2.0 * gs2[t] * in->bv[(size_t)j * T + t];
  for (t = 0; t < T; ++t) {
    const double *xq = x + (size_t)t * q;
    row.diag = -1;
    tplvm__kernel_row(k, p, q, xq, 1, xt, (size_t)m, &row);
    tplvm__kernel_cross_grad(k, p, q, xq, xt, &row, in->bw + (size_t)t * m, in->adj, in->ca, in->cb,
                             in->cw, in->dx);
    tplvm__kernel_self_grad(k, p, q, xq, sdp);
    for (c = 0; c < q; ++c)
      gx[(size_t)t * q + c] += in->dx[c] + gs2[t] * sdp[c] - (add_x ? gz[(size_t)t * dw + c] : 0.0);
  }
  return f;
}

/* -ln p(z_t | x_t) of T frames under the pose GP (normalised units; NaN channels are
   missing), with the model's lambda/2 |x|^2: returns it, adds its gradient in x to gx (T x q)
   and leaves the gradient in z in in->bgz (T x d). */
static double tplvm__pose_nll(tplvm__inf *in, const double *xs, int T, const double *z,
                              double *gx) {
  const tplvm_gplvm *m = in->m;
  int q = m->q, t, c;
  double f = tplvm__gp_nll_batch(in, &m->kernel, &in->pplan, xs, T, m->post_xt, m->pb_n, m->post_l,
                                 m->sp_m ? m->post_la : NULL, m->post_alpha, m->d, 0, z, gx);
  if (m->lambda > 0.0)
    for (t = 0; t < T; ++t)
      for (c = 0; c < q; ++c) {
        double v = xs[(size_t)t * q + c];
        f += 0.5 * m->lambda * v * v;
        gx[(size_t)t * q + c] += m->lambda * v;
      }
  return f;
}

/* -ln of the one-step densities of activity in->act along xs (T x q), sum_t |x_t+1 -
   mu_a(x_t)|^2 / (2 s_a^2(x_t)) + Q/2 ln s_a^2(x_t); adds its gradient to g (T x q). */
static double tplvm__dyn_nll(tplvm__inf *in, const double *xs, int T, double *g) {
  const tplvm_gplvm *m = in->m;
  int a = in->act, off = m->db_off[a], na, q = m->q, t, c;
  const double *l, *l2;
  double f;
  if (T < 2) return 0.0;
  l = tplvm__dyn_fac(m, a, &na, &l2);
  f = tplvm__gp_nll_batch(in, &m->dkern[a], &in->dplan, xs, T - 1, m->dpost_xt + (size_t)off * q,
                          na, l, l2, m->dpost_a + (size_t)off * q, q, m->diff, xs + q, g);
  for (t = 0; t + 1 < T; ++t)
    for (c = 0; c < q; ++c) g[(size_t)(t + 1) * q + c] += in->bgz[(size_t)t * q + c];
  return f;
}

/* The largest matrix dimension of the batch's products. */
static size_t tplvm__inf_dim(const tplvm_gplvm *m, int T) {
  return (size_t)TPLVM__MAX(TPLVM__MAX(tplvm__inf_basis(m), T), TPLVM__MAX(m->d, m->q));
}

/* Whether a GP of the model is sparse: its predictive variance needs a second solve. */
static int tplvm__inf_sparse(const tplvm_gplvm *m) {
  return m->sp_m > 0 || (m->n_act && m->dz_off[m->n_act] > 0);
}

/* Scratch doubles of a tplvm__inf for model m and T frames, as tplvm__inf_carve lays them out. */
static size_t tplvm__inf_scratch(const tplvm_gplvm *m, int T) {
  size_t n = (size_t)tplvm__inf_basis(m), w = (size_t)TPLVM__MAX(m->d, m->q);
  return (2u * TPLVM_KERNEL_MAX_NODES + 5u) * n + 2u * m->q + 64u +
         (tplvm__inf_sparse(m) ? 4u : 3u) * (size_t)T * n + 2u * (size_t)T * w + 3u * (size_t)T +
         tplvm__la_work_size((int)tplvm__inf_dim(m, T));
}

static void tplvm__inf_carve(tplvm__inf *in, double *p, int T) {
  const tplvm_gplvm *m = in->m;
  size_t n = (size_t)tplvm__inf_basis(m), w = (size_t)TPLVM__MAX(m->d, m->q);
  in->row_val = p;
  p += (TPLVM_KERNEL_MAX_NODES + 2u) * n;
  in->adj = p;
  p += (size_t)TPLVM_KERNEL_MAX_NODES * n;
  in->ca = p;
  p += n;
  in->cb = p;
  p += n;
  in->cw = p;
  p += n;
  in->dx = p;
  p += 2u * m->q + 64u;
  in->bk = p;
  p += (size_t)T * n;
  in->bv = p;
  p += (size_t)T * n;
  in->bw = p;
  p += (size_t)T * n;
  in->bv2 = NULL;
  if (tplvm__inf_sparse(m)) {
    in->bv2 = p;
    p += (size_t)T * n;
  }
  in->bmu = p;
  p += (size_t)T * w;
  in->bgz = p;
  p += (size_t)T * w;
  in->bs2 = p;
  p += 3u * (size_t)T;
  in->la.backend = m->la.backend;
  in->la.dim = (int)tplvm__inf_dim(m, T);
  in->la.work = p;
  in->la.nws = 1; /* one workspace of its own: serial */
  in->la.par = NULL;
}

static tplvm_real tplvm__infer_eval(void *user, const tplvm_real *xs, tplvm_real *g, int nv) {
  tplvm__inf *in = (tplvm__inf *)user;
  const double w = in->m->dyn_w;
  double f;
  int i;
  memset(g, 0, (size_t)nv * sizeof(double));
  f = tplvm__pose_nll(in, xs, in->T, in->y, g);
  if (in->act < 0) return f;
  if (w == 1.0) return f + tplvm__dyn_nll(in, xs, in->T, g);
  memset(in->gd, 0, (size_t)nv * sizeof(double)); /* balanced: the fit's D/Q weight */
  f += w * tplvm__dyn_nll(in, xs, in->T, in->gd);
  for (i = 0; i < nv; ++i) g[i] += w * in->gd[i];
  return f;
}

/* Checks of an inference description against model m (the codes tplvm_gplvm_infer_from
   documents). */
static tplvm_result tplvm__infer_check(const tplvm_gplvm *m, const tplvm_infer_desc *d,
                                       tplvm_lbfgs_param *prm) {
  int t, c;
  tplvm_result r;
  if (!d->y) return TPLVM__FAIL(&m->ctx, TPLVM_ERR_NULL_ARGUMENT, "infer: y");
  if (d->T < 1) return TPLVM__FAIL(&m->ctx, TPLVM_ERR_INVALID_SIZE, "infer: T < 1");
  if (d->ldy < (size_t)m->d || (d->x_start && d->ld_start < (size_t)m->q))
    return TPLVM__FAIL(&m->ctx, TPLVM_ERR_INVALID_STRIDE, "infer: leading dimension");
  if (d->activity >= 0 && !m->n_act) return TPLVM__FAIL(&m->ctx, TPLVM_ERR_NO_DYNAMICS, "infer");
  if (d->activity < -1 || d->activity >= (m->n_act ? m->n_act : 1))
    return TPLVM__FAIL(&m->ctx, TPLVM_ERR_INVALID_ACTIVITY, "infer: activity");
  for (t = 0; t < d->T; ++t) {
    int seen = 0;
    for (c = 0; c < m->d; ++c) {
      double v = d->y[(size_t)t * d->ldy + c];
      if (v != v) continue;
      if (fabs(v) > DBL_MAX)
        return TPLVM__FAILI(&m->ctx, TPLVM_ERR_NOT_FINITE, "infer: Inf in y, frame", t);
      seen = 1;
    }
    if (!seen)
      return TPLVM__FAILI(&m->ctx, TPLVM_ERR_NO_OBSERVED, "infer: every channel missing in frame",
                          t);
  }
  if (d->x_start && !tplvm__all_finite_2d(d->x_start, d->T, m->q, d->ld_start))
    return TPLVM__FAIL(&m->ctx, TPLVM_ERR_NOT_FINITE, "infer: x_start");
  if (d->param)
    *prm = *d->param;
  else
    tplvm_lbfgs_param_init(prm);
  if ((r = tplvm_lbfgs_param_validate(prm)) < 0)
    return TPLVM__FAIL(&m->ctx, r, tplvm__lbfgs_field(r));
  if (!tplvm__size_ok((size_t)d->T, (size_t)m->d + 4u * m->q, 2))
    return TPLVM__FAIL(&m->ctx, TPLVM_ERR_INVALID_SIZE, "infer: T too large");
  return TPLVM_OK;
}

/* An inference's arrays: normalised frames yn (T x d), the candidates' and the result's
   latent points (T x q each), the balanced gradient buffer, the objective's scratch and the
   L-BFGS workspace, in one block. */
typedef struct tplvm__infer_ws {
  double *blk, *yn, *xs, *xc, *work;
  tplvm__inf in;
} tplvm__infer_ws;

static tplvm_result tplvm__infer_open(const tplvm_gplvm *m, const tplvm_infer_desc *d,
                                      const tplvm_lbfgs_param *prm, tplvm__infer_ws *w) {
  size_t T = (size_t)d->T, q = (size_t)m->q, nv = T * q, wbytes, scr_n;
  double *p;
  int t, c;
  wbytes = tplvm_lbfgs_workspace_size((int)nv, prm->m);
  if (!wbytes || nv > (size_t)0x7fffffff)
    return TPLVM__FAIL(&m->ctx, TPLVM_ERR_INVALID_SIZE, "infer: too large");
  scr_n = tplvm__inf_scratch(m, d->T);
  w->blk = (double *)tplvm__alloc(&m->ctx, (T * m->d + 3 * nv + scr_n) * sizeof(double) + wbytes);
  if (!w->blk) return TPLVM__FAIL(&m->ctx, TPLVM_ERR_OUT_OF_MEMORY, "infer: workspace");
  w->yn = w->blk;
  w->xs = w->yn + T * m->d;
  w->xc = w->xs + nv;
  w->in.gd = w->xc + nv;
  p = w->in.gd + nv;
  w->in.m = m;
  tplvm__inf_carve(&w->in, p, d->T);
  w->work = p + scr_n;
  for (t = 0; t < d->T; ++t)
    for (c = 0; c < m->d; ++c) {
      double v = d->y[(size_t)t * d->ldy + c];
      w->yn[(size_t)t * m->d + c] = v != v ? v : (v - m->mean[c]) / m->scale[c];
    }
  w->in.T = d->T;
  w->in.act = d->activity;
  w->in.y = w->yn;
  tplvm__kernel_plan(&m->kernel, &w->in.pplan);
  if (d->activity >= 0) tplvm__kernel_plan(&m->dkern[d->activity], &w->in.dplan);
  return TPLVM_OK;
}

/* Each frame at the training latent point whose data frame is nearest in its observed
   channels (normalised units), as GPmat starts. */
static void tplvm__infer_nearest(const tplvm_gplvm *m, int T, const double *yn, double *xs) {
  int t, i, c, q = m->q, d = m->d;
  for (t = 0; t < T; ++t) {
    double best = HUGE_VAL;
    int bi = 0;
    for (i = 0; i < m->n; ++i) {
      double dist = 0.0;
      for (c = 0; c < d; ++c) {
        double v = yn[(size_t)t * d + c];
        if (v == v) dist += (v - m->y[(size_t)i * d + c]) * (v - m->y[(size_t)i * d + c]);
      }
      if (dist < best) {
        best = dist;
        bi = i;
      }
    }
    memcpy(xs + (size_t)t * q, m->x + (size_t)bi * q, (size_t)q * sizeof(double));
  }
}

TPLVM_DEF tplvm_result tplvm_gplvm_infer_objective(const tplvm_gplvm *m, const tplvm_infer_desc *d,
                                                   const tplvm_real *x, size_t ldx, tplvm_real *f,
                                                   tplvm_real *grad) {
  tplvm_lbfgs_param prm;
  tplvm__infer_ws w;
  tplvm_result r;
  double v;
  int t, q;
  if (!m || !d || !x || !f)
    return TPLVM__FAIL(TPLVM__CTX(m), TPLVM_ERR_NULL_ARGUMENT,
                       "gplvm_infer_objective: m or d or x or f NULL");
  if ((r = tplvm__infer_check(m, d, &prm)) < 0) return r;
  q = m->q;
  if (ldx < (size_t)q)
    return TPLVM__FAIL(&m->ctx, TPLVM_ERR_INVALID_STRIDE, "infer objective: ldx");
  if (!tplvm__all_finite_2d(x, d->T, q, ldx))
    return TPLVM__FAIL(&m->ctx, TPLVM_ERR_NOT_FINITE, "infer objective: x");
  if ((r = tplvm__infer_open(m, d, &prm, &w)) < 0) return r;
  for (t = 0; t < d->T; ++t)
    memcpy(w.xs + (size_t)t * q, x + (size_t)t * ldx, (size_t)q * sizeof(double));
  v = tplvm__infer_eval(&w.in, w.xs, w.xc, d->T * q);
  if (v != v || fabs(v) > DBL_MAX || !tplvm__all_finite(w.xc, (size_t)d->T * q)) {
    tplvm__free(&m->ctx, w.blk);
    return TPLVM__FAIL(&m->ctx, TPLVM_ERR_NOT_FINITE, "infer objective: not finite at x");
  }
  *f = v;
  if (grad) memcpy(grad, w.xc, (size_t)d->T * q * sizeof(double));
  tplvm__free(&m->ctx, w.blk);
  return TPLVM_OK;
}

TPLVM_DEF tplvm_result tplvm_gplvm_infer_from(const tplvm_gplvm *m, const tplvm_infer_desc *d,
                                              tplvm_real *x, size_t ldx, tplvm_real *y_full,
                                              size_t ldyf, tplvm_infer_info *report) {
  tplvm_lbfgs_param prm;
  tplvm_lbfgs_info lr;
  tplvm__infer_ws w;
  tplvm_result r;
  double fs[TPLVM_INFER_START_COUNT], fbest = HUGE_VAL, fend;
  int t, c, k, q, nv, best = TPLVM_INFER_START_NEAREST;
  size_t bytes;
  if (!m || !d || !x)
    return TPLVM__FAIL(TPLVM__CTX(m), TPLVM_ERR_NULL_ARGUMENT,
                       "gplvm_infer_from: m or d or x NULL");
  if ((r = tplvm__infer_check(m, d, &prm)) < 0) return r;
  q = m->q;
  if (ldx < (size_t)q || (y_full && ldyf < (size_t)m->d))
    return TPLVM__FAIL(&m->ctx, TPLVM_ERR_INVALID_STRIDE, "infer: leading dimension");
  if ((r = tplvm__infer_open(m, d, &prm, &w)) < 0) return r;
  nv = d->T * q;
  bytes = (size_t)nv * sizeof(double);
  for (k = 0; k < TPLVM_INFER_START_COUNT; ++k) fs[k] = NAN;
  /* the candidates, each scored by the objective to be minimised; the best goes to xs */
  for (k = 0; k < TPLVM_INFER_START_COUNT; ++k) {
    double v;
    if (k == TPLVM_INFER_START_NEAREST) {
      tplvm__infer_nearest(m, d->T, w.yn, w.xc);
    } else if (k == TPLVM_INFER_START_FRAMES) {
      if (d->activity < 0) continue; /* without dynamics it is the run below */
      tplvm__infer_nearest(m, d->T, w.yn, w.xc);
      w.in.act = -1;
      r = tplvm_lbfgs(&m->ctx, nv, w.xc, NULL, tplvm__infer_eval, NULL, &w.in, &prm, w.work, NULL);
      w.in.act = d->activity;
      if (r < 0) break;
    } else {
      if (!d->x_start) continue;
      for (t = 0; t < d->T; ++t)
        memcpy(w.xc + (size_t)t * q, d->x_start + (size_t)t * d->ld_start,
               (size_t)q * sizeof(double));
    }
    v = tplvm__infer_eval(&w.in, w.xc, (double *)w.work, nv); /* the workspace is free here */
    fs[k] = v == v && fabs(v) <= DBL_MAX ? v : HUGE_VAL;
    if (fs[k] < fbest || k == TPLVM_INFER_START_NEAREST) {
      fbest = fs[k];
      best = k;
      memcpy(w.xs, w.xc, bytes);
    }
  }
  if (r >= 0)
    r = tplvm_lbfgs(&m->ctx, nv, w.xs, &fend, tplvm__infer_eval, NULL, &w.in, &prm, w.work, &lr);
  if (r < 0) {
    tplvm__free(&m->ctx, w.blk);
    return r;
  }
  for (t = 0; t < d->T; ++t)
    memcpy(x + (size_t)t * ldx, w.xs + (size_t)t * q, (size_t)q * sizeof(double));
  if (y_full) { /* observed channels as given, missing ones the posterior mean at x */
    tplvm__gp_means(&w.in, &m->kernel, &w.in.pplan, w.xs, d->T, m->post_xt, m->pb_n, m->post_alpha,
                    m->d, NULL);
    for (t = 0; t < d->T; ++t)
      for (c = 0; c < m->d; ++c) {
        double v = d->y[(size_t)t * d->ldy + c];
        y_full[(size_t)t * ldyf + c] =
            v == v ? v : w.in.bmu[(size_t)t * m->d + c] * m->scale[c] + m->mean[c];
      }
  }
  if (report) {
    report->lbfgs = lr;
    report->start = (tplvm_infer_start)best;
    for (k = 0; k < TPLVM_INFER_START_COUNT; ++k) report->f_start[k] = fs[k];
    report->f = fend;
  }
  tplvm__free(&m->ctx, w.blk);
  return r;
}

TPLVM_DEF tplvm_result tplvm_gplvm_infer(const tplvm_gplvm *m, int T, const tplvm_real *y,
                                         size_t ldy, int activity, const tplvm_lbfgs_param *param,
                                         tplvm_real *x, size_t ldx, tplvm_real *y_full, size_t ldyf,
                                         tplvm_lbfgs_info *report) {
  tplvm_infer_desc d;
  tplvm_infer_info rep;
  tplvm_result r;
  if (!m || !y || !x)
    return TPLVM__FAIL(TPLVM__CTX(m), TPLVM_ERR_NULL_ARGUMENT, "gplvm_infer: m or y or x NULL");
  memset(&d, 0, sizeof d);
  d.T = T;
  d.y = y;
  d.ldy = ldy;
  d.activity = activity;
  d.param = param;
  r = tplvm_gplvm_infer_from(m, &d, x, ldx, y_full, ldyf, &rep);
  if (r >= 0 && report) *report = rep.lbfgs;
  return r;
}

/* ============================================================================================
   >>impl-motion  the motion type, and the text tokenizer BVH and ASF share
   ============================================================================================ */

typedef struct tplvm__tok {
  const char *p, *end;
  int line;      /* line of the read position */
  const char *t; /* current token */
  size_t n;
  int tline; /* line of the current token */
} tplvm__tok;

static int tplvm__tok_next(tplvm__tok *k) {
  while (k->p < k->end && (*k->p == ' ' || *k->p == '\t' || *k->p == '\r' || *k->p == '\n')) {
    if (*k->p == '\n') k->line++;
    k->p++;
  }
  if (k->p >= k->end) { /* errors at the end of the input report its last line */
    k->tline = k->line;
    return 0;
  }
  k->t = k->p;
  k->tline = k->line;
  if (*k->p == '{' || *k->p == '}') {
    k->p++;
  } else {
    while (k->p < k->end && *k->p != ' ' && *k->p != '\t' && *k->p != '\r' && *k->p != '\n' &&
           *k->p != '{' && *k->p != '}')
      k->p++;
  }
  k->n = (size_t)(k->p - k->t);
  return 1;
}

static int tplvm__tok_is(const tplvm__tok *k, const char *w) {
  size_t n = strlen(w);
  return k->n == n && memcmp(k->t, w, n) == 0;
}

/* The token as a finite number (locale-independent, correctly rounded). */
static int tplvm__tok_number(const tplvm__tok *k, double *v) {
  return k->n > 0 && tplvm__parse_double(k->t, k->n, v);
}

TPLVM_DEF int tplvm_motion_find_joint(const tplvm_motion *m, const char *name) {
  int j;
  if (!m || !name || !m->joints) return -1;
  for (j = 0; j < m->n_joints; ++j)
    if (strcmp(m->joints[j].name, name) == 0) return j;
  return -1;
}

TPLVM_DEF void tplvm_motion_destroy(tplvm_motion *b) {
  tplvm_context ctx;
  if (!b) return;
  ctx = b->ctx;
  tplvm__free(&ctx, b->joints);
  tplvm__free(&ctx, b->motion);
  tplvm__free(&ctx, b);
}

/* Offsets are bounded so that sums over a chain of TPLVM_MAX_JOINTS joints stay finite. */
#define TPLVM__MAX_OFFSET 1e300
static int tplvm__offset_ok(const double *o) {
  return fabs(o[0]) <= TPLVM__MAX_OFFSET && fabs(o[1]) <= TPLVM__MAX_OFFSET &&
         fabs(o[2]) <= TPLVM__MAX_OFFSET;
}

/* A skeleton every function here can walk: parents before children (so no cycles), each
   joint's channels valid and inside the row, channels laid out in joint order, finite
   offsets and axis frames. Motions made by the parsers always pass; hand-made ones are
   checked because FK trusts these fields. */
static tplvm_result tplvm__skel_check(const tplvm_motion *m) {
  int j, c, next = 0;
  if (!m || !m->joints) return TPLVM_ERR_NULL_ARGUMENT;
  if (m->n_joints < 1 || m->n_joints > TPLVM_MAX_JOINTS || m->n_channels < 0 ||
      m->n_channels > 6 * TPLVM_MAX_JOINTS)
    return TPLVM_ERR_INVALID_SIZE;
  for (j = 0; j < m->n_joints; ++j) {
    const tplvm_joint *jt = &m->joints[j];
    if ((j == 0) != (jt->parent == -1) || jt->parent >= j || jt->parent < -1 ||
        jt->n_channels < 0 || jt->n_channels > 6 || jt->first_channel != next ||
        !tplvm__flag_ok(jt->rot_reversed) || !tplvm__offset_ok(jt->offset) ||
        !tplvm__all_finite(jt->axis, 9) || (jt->has_end && !tplvm__offset_ok(jt->end_offset)))
      return TPLVM_ERR_INVALID_SKELETON;
    for (c = 0; c < jt->n_channels; ++c)
      if ((int)jt->channel[c] < 0 || (int)jt->channel[c] >= TPLVM_CH_COUNT)
        return TPLVM_ERR_INVALID_SKELETON;
    next += jt->n_channels;
  }
  return next == m->n_channels ? TPLVM_OK : TPLVM_ERR_INVALID_SKELETON;
}

/* ============================================================================================
   >>impl-bvh
   ============================================================================================ */

typedef struct tplvm__bvhp {
  const tplvm_context *ctx;
  tplvm__tok k;
  tplvm_motion *b;
  int cap;
  tplvm_parse_info err;
} tplvm__bvhp;

static tplvm_result tplvm__bvh_fail(tplvm__bvhp *P, const char *what) {
  P->err.line = P->k.tline ? P->k.tline : P->k.line;
#ifdef TPLVM_NO_STRINGS
  (void)what;
  P->err.what = "";
#else
  P->err.what = what;
#endif
  return TPLVM_ERR_PARSE;
}

/* the next token, which must exist */
static int tplvm__bvh_want(tplvm__bvhp *P) { return tplvm__tok_next(&P->k); }

static tplvm_result tplvm__bvh_offset(tplvm__bvhp *P, double *o) {
  int c;
  for (c = 0; c < 3; ++c)
    if (!tplvm__bvh_want(P) || !tplvm__tok_number(&P->k, &o[c]))
      return tplvm__bvh_fail(P, "OFFSET needs three numbers");
    else if (!(fabs(o[c]) <= TPLVM__MAX_OFFSET))
      return tplvm__bvh_fail(P, "an OFFSET beyond 1e300 (forward kinematics would overflow)");
  return TPLVM_OK;
}

static void tplvm__joint_init(tplvm_joint *j, int parent) {
  memset(j, 0, sizeof *j);
  j->parent = parent;
  j->axis[0] = j->axis[4] = j->axis[8] = 1.0;
}

/* A joint whose rotation is its channels' product alone, as BVH has it. */
static int tplvm__joint_plain(const tplvm_joint *j) {
  static const double id[9] = {1, 0, 0, 0, 1, 0, 0, 0, 1};
  int k;
  for (k = 0; k < 9; ++k)
    if (j->axis[k] != id[k]) return 0;
  return !j->rot_reversed;
}

static tplvm_result tplvm__bvh_joint(tplvm__bvhp *P, int parent, int depth) {
  static const char *names[6] = {"Xposition", "Yposition", "Zposition",
                                 "Xrotation", "Yrotation", "Zrotation"};
  tplvm_motion *b = P->b;
  tplvm_joint *j;
  int idx, c, t;
  tplvm_result r;
  if (depth > 256) return tplvm__bvh_fail(P, "hierarchy nested too deeply");
  if (b->n_joints >= TPLVM_MAX_JOINTS) return tplvm__bvh_fail(P, "too many joints");
  if (b->n_joints == P->cap) { /* grow by doubling */
    int nc = P->cap ? 2 * P->cap : 32;
    tplvm_joint *nj = (tplvm_joint *)tplvm__alloc(P->ctx, (size_t)nc * sizeof *nj);
    if (!nj) return TPLVM_ERR_OUT_OF_MEMORY;
    if (b->joints) memcpy(nj, b->joints, (size_t)b->n_joints * sizeof *nj);
    tplvm__free(P->ctx, b->joints);
    b->joints = nj;
    P->cap = nc;
  }
  idx = b->n_joints++;
  j = &b->joints[idx];
  tplvm__joint_init(j, parent);
  j->first_channel = b->n_channels; /* where a CHANNELS line will put them, if any */
  if (!tplvm__bvh_want(P) || tplvm__tok_is(&P->k, "{"))
    return tplvm__bvh_fail(P, "joint name missing");
  if (P->k.n >= TPLVM_JOINT_NAME)
    return tplvm__bvh_fail(P, "a joint name is longer than 63 characters");
  memcpy(j->name, P->k.t, P->k.n);
  for (c = 0; c < idx; ++c) /* names are keys (tools address joints by them): each once */
    if (strcmp(b->joints[c].name, j->name) == 0) {
      tplvm__bvh_fail(P, "two joints have one name");
      return TPLVM_ERR_JOINT_NAME;
    }
  if (!tplvm__bvh_want(P) || !tplvm__tok_is(&P->k, "{"))
    return tplvm__bvh_fail(P, "'{' expected after the joint name");
  for (;;) {
    if (!tplvm__bvh_want(P)) return tplvm__bvh_fail(P, "unexpected end inside a joint");
    j = &b->joints[idx]; /* the array may have moved */
    if (tplvm__tok_is(&P->k, "}")) return TPLVM_OK;
    if (tplvm__tok_is(&P->k, "OFFSET")) {
      if ((r = tplvm__bvh_offset(P, j->offset)) < 0) return r;
    } else if (tplvm__tok_is(&P->k, "CHANNELS")) {
      double nv;
      if (!tplvm__bvh_want(P) || !tplvm__tok_number(&P->k, &nv) || nv < 0 || nv > 6 ||
          nv != floor(nv))
        return tplvm__bvh_fail(P, "CHANNELS needs a count from 0 to 6");
      if (j->n_channels || j->first_channel != b->n_channels)
        return tplvm__bvh_fail(P, "CHANNELS must come once, before the joint's children");
      j->n_channels = (int)nv;
      j->first_channel = b->n_channels;
      for (c = 0; c < j->n_channels; ++c) {
        if (!tplvm__bvh_want(P)) return tplvm__bvh_fail(P, "channel name missing");
        for (t = 0; t < 6 && !tplvm__tok_is(&P->k, names[t]); ++t) {}
        if (t == 6) return tplvm__bvh_fail(P, "unknown channel (X/Y/Z position or rotation)");
        j->channel[c] = (tplvm_channel)t;
      }
      b->n_channels += j->n_channels;
    } else if (tplvm__tok_is(&P->k, "JOINT")) {
      if ((r = tplvm__bvh_joint(P, idx, depth + 1)) < 0) return r;
    } else if (tplvm__tok_is(&P->k, "End")) {
      if (!tplvm__bvh_want(P) || !tplvm__tok_is(&P->k, "Site"))
        return tplvm__bvh_fail(P, "'End Site' expected");
      if (!tplvm__bvh_want(P) || !tplvm__tok_is(&P->k, "{"))
        return tplvm__bvh_fail(P, "'{' expected after End Site");
      if (!tplvm__bvh_want(P) || !tplvm__tok_is(&P->k, "OFFSET"))
        return tplvm__bvh_fail(P, "OFFSET expected in End Site");
      if (j->has_end) return tplvm__bvh_fail(P, "a second End Site");
      if ((r = tplvm__bvh_offset(P, j->end_offset)) < 0) return r;
      j->has_end = 1;
      if (!tplvm__bvh_want(P) || !tplvm__tok_is(&P->k, "}"))
        return tplvm__bvh_fail(P, "'}' expected after the End Site");
    } else {
      return tplvm__bvh_fail(P, "OFFSET, CHANNELS, JOINT, End Site or '}' expected");
    }
  }
}

TPLVM_DEF tplvm_result tplvm_bvh_load(const tplvm_context *ctx, const char *text, size_t len,
                                      tplvm_motion **out, tplvm_parse_info *err) {
  tplvm__bvhp P;
  tplvm_result r;
  double nf, ft;
  size_t i, total;
  if (!text || !out) return TPLVM__FAIL(ctx, TPLVM_ERR_NULL_ARGUMENT, "bvh_load: text or out NULL");
  memset(&P, 0, sizeof P);
  P.ctx = ctx;
  P.k.p = text;
  P.k.end = text + len;
  P.k.line = 1;
  P.b = (tplvm_motion *)tplvm__alloc(ctx, sizeof *P.b);
  if (!P.b) return TPLVM__FAIL(ctx, TPLVM_ERR_OUT_OF_MEMORY, "bvh: object");
  memset(P.b, 0, sizeof *P.b);
  if (ctx) P.b->ctx = *ctx;
  P.b->length_unit = 1.0;
  r = TPLVM_OK;
  if (!tplvm__tok_next(&P.k) || !tplvm__tok_is(&P.k, "HIERARCHY"))
    r = tplvm__bvh_fail(&P, "HIERARCHY expected");
  else if (!tplvm__tok_next(&P.k) || !tplvm__tok_is(&P.k, "ROOT"))
    r = tplvm__bvh_fail(&P, "ROOT expected");
  else
    r = tplvm__bvh_joint(&P, -1, 0);
  if (r == TPLVM_OK) {
    if (!tplvm__tok_next(&P.k) || !tplvm__tok_is(&P.k, "MOTION"))
      r = tplvm__bvh_fail(&P, "MOTION expected after the hierarchy");
    else if (!tplvm__tok_next(&P.k) || !tplvm__tok_is(&P.k, "Frames:"))
      r = tplvm__bvh_fail(&P, "'Frames:' expected");
    else if (!tplvm__tok_next(&P.k) || !tplvm__tok_number(&P.k, &nf) || nf < 0 || nf != floor(nf) ||
             nf > 1e9)
      r = tplvm__bvh_fail(&P, "a frame count expected");
    else if (!tplvm__tok_next(&P.k) || !tplvm__tok_is(&P.k, "Frame") || !tplvm__tok_next(&P.k) ||
             !tplvm__tok_is(&P.k, "Time:"))
      r = tplvm__bvh_fail(&P, "'Frame Time:' expected");
    else if (!tplvm__tok_next(&P.k) || !tplvm__tok_number(&P.k, &ft) || !(ft > 0.0))
      r = tplvm__bvh_fail(&P, "a positive frame time expected");
  }
  if (r == TPLVM_OK) {
    P.b->n_frames = (int)nf;
    P.b->frame_time = ft;
    total = (size_t)P.b->n_frames * (size_t)P.b->n_channels;
    if (P.b->n_channels && total / P.b->n_channels != (size_t)P.b->n_frames)
      r = tplvm__bvh_fail(&P, "too many frames");
    else if (!P.b->n_channels && (size_t)P.b->n_frames > len) /* memory bounded by the input */
      r = tplvm__bvh_fail(&P, "more frames than the file has bytes");
    else if (total > len / 2 + 1)
      r = tplvm__bvh_fail(&P, "fewer values than the frame count needs");
    else {
      P.b->motion = (double *)tplvm__alloc(ctx, (total ? total : 1) * sizeof(double));
      if (!P.b->motion) r = TPLVM_ERR_OUT_OF_MEMORY;
      for (i = 0; r == TPLVM_OK && i < total; ++i) {
        if (!tplvm__tok_next(&P.k))
          r = tplvm__bvh_fail(&P, "the motion ends early");
        else if (!tplvm__tok_number(&P.k, &P.b->motion[i]))
          r = tplvm__bvh_fail(&P, "a number expected in the motion");
      }
      if (r == TPLVM_OK && tplvm__tok_next(&P.k))
        r = tplvm__bvh_fail(&P, "more values than the frame count");
    }
  }
  if (r < 0) {
    if (err) *err = P.err;
    tplvm_motion_destroy(P.b);
    return TPLVM__FAIL(ctx, r, r == TPLVM_ERR_PARSE ? "bvh_load: parse" : "bvh_load");
  }
  if (err) {
    err->line = 0;
    err->what = "";
  }
  *out = P.b;
  return TPLVM_OK;
}

/* A joint's channels as written: type, source channel (-1: none) and a value added to it.
   Portable: the position channels as three (when any, always at the root) carrying the
   offset too, since importers take position channels as the whole local position and ignore
   the OFFSET (written as 0 then); then its rotations in their order and the missing axes
   after them. Returns the count, or -1 for a repeated axis (rotation or position). */
static int tplvm__bvh_layout(const tplvm_joint *j, unsigned flags, tplvm_channel *ch, int *src,
                             double *add) {
  int c, k = 0, pos[3] = {-1, -1, -1}, has_pos = j->parent < 0, seen[3] = {0, 0, 0};
  if (flags & TPLVM_BVH_OWN_CHANNELS) {
    for (c = 0; c < j->n_channels; ++c) {
      ch[c] = j->channel[c];
      src[c] = j->first_channel + c;
      add[c] = 0.0;
    }
    return j->n_channels;
  }
  for (c = 0; c < j->n_channels; ++c)
    if (j->channel[c] <= TPLVM_CH_ZPOS) {
      if (pos[j->channel[c]] >= 0) return -1; /* FK adds repeated positions: not one channel */
      pos[j->channel[c]] = j->first_channel + c;
      has_pos = 1;
    }
  if (has_pos)
    for (c = 0; c < 3; ++c) {
      ch[k] = (tplvm_channel)(TPLVM_CH_XPOS + c);
      add[k] = j->offset[c];
      src[k++] = pos[c];
    }
  for (c = 0; c < j->n_channels; ++c)
    if (j->channel[c] >= TPLVM_CH_XROT) {
      int ax = (int)j->channel[c] - TPLVM_CH_XROT;
      if (seen[ax]++) return -1;
      ch[k] = j->channel[c];
      add[k] = 0.0;
      src[k++] = j->first_channel + c;
    }
  for (c = 0; c < 3; ++c)
    if (!seen[c]) {
      ch[k] = (tplvm_channel)(TPLVM_CH_XROT + c);
      add[k] = 0.0;
      src[k++] = -1;
    }
  return k;
}

/* A name the parser reads back as one token: non-empty, terminated, no blanks or braces.
   Portable names also avoid quotes and backslashes, which importers build animation paths
   from (pose.bones["name"]). */
static int tplvm__bvh_name_ok(const char *name, unsigned flags) {
  size_t i;
  if (!name[0] || !memchr(name, 0, TPLVM_JOINT_NAME)) return 0;
  for (i = 0; name[i]; ++i)
    if (name[i] == ' ' || name[i] == '\t' || name[i] == '\r' || name[i] == '\n' || name[i] == '{' ||
        name[i] == '}' ||
        (!(flags & TPLVM_BVH_OWN_CHANNELS) && (name[i] == '"' || name[i] == '\\')))
      return 0;
  return 1;
}

/* Depth-first order of the joints (children in index order) into order, each joint's depth
   into depth (stack: n_joints entries of scratch); the parser's limit is 256 levels. */
static tplvm_result tplvm__bvh_order(const tplvm_motion *b, int *order, int *depth, int *stack) {
  int n = 0, top = 0, j, k;
  stack[top++] = 0;
  depth[0] = 0;
  while (top) {
    j = stack[--top];
    order[n++] = j;
    if (depth[j] > 256) return TPLVM_ERR_TOO_DEEP;
    for (k = b->n_joints - 1; k > j; --k) /* pushed in reverse: popped in index order */
      if (b->joints[k].parent == j) {
        depth[k] = depth[j] + 1;
        stack[top++] = k;
      }
  }
  return n == b->n_joints ? TPLVM_OK : TPLVM_ERR_INVALID_SKELETON;
}

static void tplvm__sb_indent(tplvm__sb *sb, int depth) {
  int i;
  for (i = 0; i < depth; ++i) tplvm__sb_put(sb, "\t");
}

static void tplvm__bvh_close(tplvm__sb *sb, int depth) {
  tplvm__sb_indent(sb, depth);
  tplvm__sb_put(sb, "}\n");
}

static void tplvm__bvh_write_hierarchy(const tplvm_motion *b, unsigned flags, const int *order,
                                       const int *depth, tplvm__sb *sb) {
  static const char *names[6] = {"Xposition", "Yposition", "Zposition",
                                 "Xrotation", "Yrotation", "Zrotation"};
  int i, c, k, n;
  tplvm_channel ch[6];
  int src[6];
  double add[6];
  tplvm__sb_put(sb, "HIERARCHY\n");
  for (i = 0; i < b->n_joints; ++i) {
    const tplvm_joint *j = &b->joints[order[i]];
    int d = depth[order[i]], next = i + 1 < b->n_joints ? depth[order[i + 1]] : 0;
    tplvm__sb_indent(sb, d);
    tplvm__sb_put(sb, j->parent < 0 ? "ROOT " : "JOINT ");
    tplvm__sb_put(sb, j->name);
    tplvm__sb_put(sb, "\n");
    tplvm__sb_indent(sb, d);
    tplvm__sb_put(sb, "{\n");
    tplvm__sb_indent(sb, d + 1);
    n = tplvm__bvh_layout(j, flags, ch, src, add);
    tplvm__sb_put(sb, "OFFSET"); /* 0 when position channels carry it (portable) */
    for (c = 0; c < 3; ++c) {
      tplvm__sb_put(sb, " ");
      tplvm__sb_num(sb, n > 0 && ch[0] == TPLVM_CH_XPOS && !(flags & TPLVM_BVH_OWN_CHANNELS)
                            ? 0.0
                            : j->offset[c]);
    }
    tplvm__sb_put(sb, "\n");
    if (n > 0 || j->parent < 0 || !(flags & TPLVM_BVH_OWN_CHANNELS)) {
      tplvm__sb_indent(sb, d + 1);
      tplvm__sb_put(sb, "CHANNELS ");
      tplvm__sb_int(sb, n);
      for (c = 0; c < n; ++c) {
        tplvm__sb_put(sb, " ");
        tplvm__sb_put(sb, names[ch[c]]);
      }
      tplvm__sb_put(sb, "\n");
    }
    for (k = d; k >= next; --k) { /* the walk leaves joints: end sites, closing braces */
      int a = order[i];
      while (depth[a] > k) a = b->joints[a].parent;
      if (b->joints[a].has_end) {
        tplvm__sb_indent(sb, k + 1);
        tplvm__sb_put(sb, "End Site\n");
        tplvm__sb_indent(sb, k + 1);
        tplvm__sb_put(sb, "{\n");
        tplvm__sb_indent(sb, k + 2);
        tplvm__sb_put(sb, "OFFSET");
        for (c = 0; c < 3; ++c) {
          tplvm__sb_put(sb, " ");
          tplvm__sb_num(sb, b->joints[a].end_offset[c]);
        }
        tplvm__sb_put(sb, "\n");
        tplvm__bvh_close(sb, k + 1);
      }
      tplvm__bvh_close(sb, k);
    }
  }
}

TPLVM_DEF tplvm_result tplvm_bvh_save(const tplvm_motion *b, unsigned flags, char *buf, size_t cap,
                                      size_t *size) {
  tplvm__sb sb;
  int f, i, c, n, order[TPLVM_MAX_JOINTS], depth[TPLVM_MAX_JOINTS], stack[TPLVM_MAX_JOINTS];
  tplvm_channel ch[6];
  int src[6];
  double add[6];
  tplvm_result r;
  if (!b || !size)
    return TPLVM__FAIL(TPLVM__CTX(b), TPLVM_ERR_NULL_ARGUMENT, "bvh_save: b or size NULL");
  if ((r = tplvm__skel_check(b)) < 0) return TPLVM__FAIL(TPLVM__CTX(b), r, "bvh_save: skeleton");
  if (flags > TPLVM_BVH_OWN_CHANNELS)
    return TPLVM__FAIL(&b->ctx, TPLVM_ERR_INVALID_ENUM, "bvh_save: flags");
  if (b->n_frames > 0 && !b->motion)
    return TPLVM__FAIL(TPLVM__CTX(b), TPLVM_ERR_NULL_ARGUMENT, "bvh_save: motion NULL");
  for (i = 0; i < b->n_joints; ++i) {
    if (!tplvm__joint_plain(&b->joints[i]))
      return TPLVM__FAILI(&b->ctx, TPLVM_ERR_NOT_BVH_READY, "bvh_save: joint", i);
    if (!tplvm__bvh_name_ok(b->joints[i].name, flags))
      return TPLVM__FAILI(TPLVM__CTX(b), TPLVM_ERR_JOINT_NAME, "bvh_save: name of joint", i);
    if (tplvm__bvh_layout(&b->joints[i], flags, ch, src, add) < 0)
      return TPLVM__FAILI(TPLVM__CTX(b), TPLVM_ERR_REPEATED_AXIS, "bvh_save: channels of joint", i);
    if (!(flags & TPLVM_BVH_OWN_CHANNELS)) /* importers key joints by name */
      for (c = 0; c < i; ++c)
        if (!strcmp(b->joints[c].name, b->joints[i].name))
          return TPLVM__FAILI(TPLVM__CTX(b), TPLVM_ERR_JOINT_NAME,
                              "bvh_save: name repeated by joint", i);
  }
  if ((r = tplvm__bvh_order(b, order, depth, stack)) < 0)
    return TPLVM__FAIL(TPLVM__CTX(b), r, "bvh_save: hierarchy");
  sb.buf = NULL;
  sb.cap = 0;
  sb.len = 0;
  for (;;) { /* once to size, once to write */
    tplvm__bvh_write_hierarchy(b, flags, order, depth, &sb);
    tplvm__sb_put(&sb, "MOTION\nFrames: ");
    tplvm__sb_int(&sb, b->n_frames);
    tplvm__sb_put(&sb, "\nFrame Time: ");
    tplvm__sb_num(&sb, b->frame_time);
    tplvm__sb_put(&sb, "\n");
    for (f = 0; f < b->n_frames; ++f) {
      const double *row = b->motion + (size_t)f * b->n_channels;
      int first = 1;
      for (i = 0; i < b->n_joints; ++i) {
        n = tplvm__bvh_layout(&b->joints[order[i]], flags, ch, src, add);
        for (c = 0; c < n; ++c, first = 0) {
          if (!first) tplvm__sb_put(&sb, " ");
          double v = src[c] < 0 ? 0.0 : row[src[c]];
          if (add[c] != 0.0) v += add[c]; /* (-0 + 0 would turn a stored -0 into +0) */
          tplvm__sb_num(&sb, v);
        }
      }
      tplvm__sb_put(&sb, "\n");
    }
    if (sb.buf || !buf) break;
    *size = sb.len;
    if (cap < sb.len)
      return TPLVM__FAIL(TPLVM__CTX(b), TPLVM_ERR_BUFFER_TOO_SMALL, "bvh_save: cap < sb.len");
    sb.buf = buf;
    sb.cap = cap;
    sb.len = 0;
  }
  *size = sb.len;
  return TPLVM_OK;
}

#ifndef TPLVM_NO_STDIO
TPLVM_DEF tplvm_result tplvm_bvh_load_file(const tplvm_context *ctx, const char *path,
                                           tplvm_motion **out, tplvm_parse_info *err) {
  char *buf;
  size_t len = 0;
  tplvm_result r;
  if (!path || !out)
    return TPLVM__FAIL(ctx, TPLVM_ERR_NULL_ARGUMENT, "bvh_load_file: path or out NULL");
  if ((r = tplvm__read_file(ctx, path, &buf, &len)) < 0)
    return TPLVM__FAIL(ctx, r, "bvh: read file");
  r = tplvm_bvh_load(ctx, buf, len, out, err);
  tplvm__free(ctx, buf);
  return r;
}

TPLVM_DEF tplvm_result tplvm_bvh_save_file(const tplvm_motion *b, unsigned flags,
                                           const char *path) {
  size_t size;
  char *buf;
  tplvm_result r;
  if (!b || !path)
    return TPLVM__FAIL(TPLVM__CTX(b), TPLVM_ERR_NULL_ARGUMENT, "bvh_save_file: b or path NULL");
  if ((r = tplvm_bvh_save(b, flags, NULL, 0, &size)) < 0) return r; /* logged there */
  buf = (char *)tplvm__alloc(&b->ctx, size ? size : 1);
  if (!buf) return TPLVM__FAIL(TPLVM__CTX(b), TPLVM_ERR_OUT_OF_MEMORY, "bvh_save_file: allocation");
  r = tplvm_bvh_save(b, flags, buf, size, &size);
  if (r == TPLVM_OK) r = tplvm__write_file(path, buf, size);
  tplvm__free(&b->ctx, buf);
  return r < 0 ? TPLVM__FAIL(&b->ctx, r, "bvh_save_file: path") : r;
}
#endif

/* ============================================================================================
   >>impl-rot   3 x 3 rotations shared by the ASF reader and the kinematics
   ============================================================================================ */

#define TPLVM__DEG (3.14159265358979323846 / 180.0)

/* sin and cos of an angle in degrees, exact at multiples of 90 degrees (so axis frames such
   as ASF's "axis 0 0 90" and right-angle poses carry no rounding). */
static void tplvm__sincos_deg(double a, double *s, double *c) {
  double rem = fmod(a, 360.0), r = rem < 0.0 ? rem + 360.0 : rem;
  if (r == 0.0 || r == 90.0 || r == 180.0 || r == 270.0) {
    int q = (int)(r / 90.0);
    *s = q == 1 ? 1.0 : q == 3 ? -1.0 : 0.0;
    *c = q == 0 ? 1.0 : q == 2 ? -1.0 : 0.0;
    return;
  }
  *s = sin(rem * TPLVM__DEG);
  *c = cos(rem * TPLVM__DEG);
}

/* Elementary rotation about axis a (0 x, 1 y, 2 z) by deg degrees, column-vector convention. */
static void tplvm__rot1(int a, double deg, double *r) {
  double c, s;
  int b = (a + 1) % 3, e = (a + 2) % 3;
  tplvm__sincos_deg(deg, &s, &c);
  memset(r, 0, 9 * sizeof(double));
  r[a * 3 + a] = 1.0;
  r[b * 3 + b] = c;
  r[b * 3 + e] = -s;
  r[e * 3 + b] = s;
  r[e * 3 + e] = c;
}

static void tplvm__m3mul(const double *a, const double *b, double *c) { /* c = a b */
  double t[9];
  int i, j;
  for (i = 0; i < 3; ++i)
    for (j = 0; j < 3; ++j)
      t[i * 3 + j] = a[i * 3] * b[j] + a[i * 3 + 1] * b[3 + j] + a[i * 3 + 2] * b[6 + j];
  memcpy(c, t, sizeof t);
}

static void tplvm__m3mul_bt(const double *a, const double *b, double *c) { /* c = a b^T */
  double t[9];
  int i, j;
  for (i = 0; i < 3; ++i)
    for (j = 0; j < 3; ++j)
      t[i * 3 + j] = a[i * 3] * b[j * 3] + a[i * 3 + 1] * b[j * 3 + 1] +
                     a[i * 3 + 2] * b[j * 3 + 2];
  memcpy(c, t, sizeof t);
}

static void tplvm__m3tmul(const double *a, const double *b, double *c) { /* c = a^T b */
  double t[9];
  int i, j;
  for (i = 0; i < 3; ++i)
    for (j = 0; j < 3; ++j) t[i * 3 + j] = a[i] * b[j] + a[3 + i] * b[3 + j] + a[6 + i] * b[6 + j];
  memcpy(c, t, sizeof t);
}

static void tplvm__m3vec(const double *a, const double *v, double *w) { /* w = a v */
  double t[3];
  int i;
  for (i = 0; i < 3; ++i) t[i] = a[i * 3] * v[0] + a[i * 3 + 1] * v[1] + a[i * 3 + 2] * v[2];
  memcpy(w, t, sizeof t);
}

/* ============================================================================================
   >>impl-asf   Acclaim skeleton (ASF) and motion (AMC) readers
   Both are line based: a keyword and its values share a line (ASF limits may continue on
   lines that start with '('), lines end at LF with an optional CR, '#' starts a comment line.
   Uses the tokenizer of >>impl-motion (tplvm__tok, tplvm__tok_is, tplvm__tok_number).
   ============================================================================================ */

#define TPLVM__ASF_SLOTS 2048 /* name index: a power of two, twice TPLVM_MAX_JOINTS */
#define TPLVM__ASF_RAD2DEG (180.0 / 3.14159265358979323846)

/* Reader over the input: the current line is k.p..k.end (no LF), its first token k.t, k.n. */
typedef struct tplvm__asf_rd {
  const char *p, *end; /* the unread input */
  int line;            /* the next line's number (1 + the LFs passed) */
  tplvm__tok k;
} tplvm__asf_rd;

static int tplvm__asf_space(char c) {
  return c == ' ' || c == '\t' || c == '\r' || c == '\v' || c == '\f';
}

/* The next token of the current line; with paren, '(' and ')' are tokens of their own. */
static int tplvm__asf_word(tplvm__tok *k, int paren) {
  while (k->p < k->end && tplvm__asf_space(*k->p)) k->p++;
  if (k->p >= k->end) return 0;
  k->t = k->p;
  if (paren && (*k->p == '(' || *k->p == ')')) {
    k->p++;
  } else {
    while (k->p < k->end && !tplvm__asf_space(*k->p) && !(paren && (*k->p == '(' || *k->p == ')')))
      k->p++;
  }
  k->n = (size_t)(k->p - k->t);
  return 1;
}

/* The next line with a token that is not a '#' comment, its first token read. 0 at the end
   of the input, k.tline then the end's line (as the BVH reader reports it). */
static int tplvm__asf_line(tplvm__asf_rd *R) {
  while (R->p < R->end) {
    const char *s = R->p, *e = (const char *)memchr(s, '\n', (size_t)(R->end - s));
    R->k.p = s;
    R->k.end = e ? e : R->end;
    R->k.line = R->k.tline = R->line;
    R->p = e ? e + 1 : R->end;
    if (e) R->line++;
    if (tplvm__asf_word(&R->k, 0) && R->k.t[0] != '#') return 1;
  }
  R->k.p = R->k.end = R->k.t = R->end;
  R->k.n = 0;
  R->k.line = R->k.tline = R->line;
  return 0;
}

static tplvm_result tplvm__asf_fail(tplvm_parse_info *e, int line, const char *what) {
  e->line = line;
#ifdef TPLVM_NO_STRINGS
  (void)what;
  e->what = "";
#else
  e->what = what;
#endif
  return TPLVM_ERR_PARSE;
}

/* token equals w ignoring ASCII case */
static int tplvm__asf_is_ci(const tplvm__tok *k, const char *w) {
  size_t i, n = strlen(w);
  if (k->n != n) return 0;
  for (i = 0; i < n; ++i) {
    char a = k->t[i], b = w[i];
    if (a >= 'A' && a <= 'Z') a = (char)(a - 'A' + 'a');
    if (b >= 'A' && b <= 'Z') b = (char)(b - 'A' + 'a');
    if (a != b) return 0;
  }
  return 1;
}

static uint32_t tplvm__asf_hash(const char *s, size_t n) { /* FNV-1a */
  uint32_t h = 2166136261u;
  size_t i;
  for (i = 0; i < n; ++i) h = (h ^ (unsigned char)s[i]) * 16777619u;
  return h;
}

/* Index of the name s[0..n) in the index slot (entry i + 1 for name i, at names + i stride;
   0 empty), or -1 with *where the free slot it would take. */
static int tplvm__asf_find(const int *slot, const char *names, size_t stride, const char *s,
                           size_t n, int *where) {
  uint32_t h = tplvm__asf_hash(s, n) & (TPLVM__ASF_SLOTS - 1);
  for (; slot[h]; h = (h + 1) & (TPLVM__ASF_SLOTS - 1)) {
    const char *nm = names + (size_t)(slot[h] - 1) * stride;
    if (n < TPLVM_JOINT_NAME && memcmp(nm, s, n) == 0 && nm[n] == 0) return slot[h] - 1;
  }
  if (where) *where = (int)h;
  return -1;
}

/* "tx" .. "rz" in any case as a tplvm_channel, else -1 */
static int tplvm__asf_channel(const tplvm__tok *k) {
  char a, b;
  if (k->n != 2) return -1;
  a = (char)(k->t[0] | 32);
  b = (char)(k->t[1] | 32);
  if ((a != 't' && a != 'r') || b < 'x' || b > 'z') return -1;
  return (a == 't' ? (int)TPLVM_CH_XPOS : (int)TPLVM_CH_XROT) + (b - 'x');
}

/* An order such as "XYZ" (any case): ord[0] the axis applied first (0 x, 1 y, 2 z). */
static int tplvm__asf_order(const tplvm__tok *k, int *ord) {
  int i, seen = 0;
  if (k->n != 3) return 0;
  for (i = 0; i < 3; ++i) {
    int a = (k->t[i] | 32) - 'x';
    if (a < 0 || a > 2 || (seen & (1 << a))) return 0;
    seen |= 1 << a;
    ord[i] = a;
  }
  return 1;
}

/* C = R_ord[2] R_ord[1] R_ord[0] (row-major, column vectors), ang[] about x, y, z. */
static void tplvm__asf_axis(const double *ang, const int *ord, int rad, double *m) {
  int i;
  memset(m, 0, 9 * sizeof(double));
  m[0] = m[4] = m[8] = 1.0;
  for (i = 0; i < 3; ++i) {
    double r[9];
    tplvm__rot1(ord[i], rad ? ang[ord[i]] * TPLVM__ASF_RAD2DEG : ang[ord[i]], r);
    tplvm__m3mul(r, m, m);
  }
}

/* ---- ASF ---------------------------------------------------------------------------------- */

enum {
  TPLVM__ASF_ID = 1,
  TPLVM__ASF_NAME = 2,
  TPLVM__ASF_DIR = 4,
  TPLVM__ASF_LEN = 8,
  TPLVM__ASF_AXIS = 16,
  TPLVM__ASF_DOF = 32,
  TPLVM__ASF_LIM = 64,
  TPLVM__ASF_MASS = 128,
  TPLVM__ASF_COF = 256,
  TPLVM__ASF_ORDER = 512,
  TPLVM__ASF_POS = 1024,
  TPLVM__ASF_ORIENT = 2048
};

typedef struct tplvm__asf_bone {
  tplvm_joint j;      /* name, channels, limits (angles in the file's unit) */
  double dir[3], len; /* joint to tip: dir * len */
  double ang[3];      /* axis angles about x, y, z (the root: orientation), file unit */
  int ord[3];         /* their order, ord[0] applied first */
  int parent, child, last, next, out; /* the tree (-1: none); out: index in the result */
  int n_limits, line, lim_line;       /* line: of the name, for errors about the bone */
  unsigned seen;                      /* keywords met */
} tplvm__asf_bone;

typedef struct tplvm__asfp {
  const tplvm_context *ctx;
  tplvm__asf_rd R;
  tplvm__asf_bone *b; /* b[0] the root, then the bones in :bonedata order */
  int nb, cap;
  int *slot; /* name index over b[].j.name */
  int rad;   /* :units angle rad */
  double unit, pos[3];
  tplvm_parse_info err;
} tplvm__asfp;

#define TPLVM__ASF_FAIL(P, what) tplvm__asf_fail(&(P)->err, (P)->R.k.tline, (what))

static int tplvm__asf_find_bone(const tplvm__asfp *P, const tplvm__tok *k, int *where) {
  const char *names = (const char *)P->b + offsetof(tplvm__asf_bone, j) +
                      offsetof(tplvm_joint, name);
  return tplvm__asf_find(P->slot, names, sizeof(tplvm__asf_bone), k->t, k->n, where);
}

/* n numbers, then the end of the line */
static tplvm_result tplvm__asf_nums(tplvm__asfp *P, double *v, int n, const char *what) {
  int i;
  for (i = 0; i < n; ++i)
    if (!tplvm__asf_word(&P->R.k, 0) || !tplvm__tok_number(&P->R.k, &v[i]))
      return TPLVM__ASF_FAIL(P, what);
  if (tplvm__asf_word(&P->R.k, 0)) return TPLVM__ASF_FAIL(P, "unexpected text after the values");
  return TPLVM_OK;
}

/* an axis order, then the end of the line */
static tplvm_result tplvm__asf_ord(tplvm__asfp *P, int *ord, const char *what) {
  if (!tplvm__asf_word(&P->R.k, 0) || !tplvm__asf_order(&P->R.k, ord))
    return TPLVM__ASF_FAIL(P, what);
  if (tplvm__asf_word(&P->R.k, 0)) return TPLVM__ASF_FAIL(P, "unexpected text after the values");
  return TPLVM_OK;
}

/* the rest of the line: distinct channels (root order or bone dof) */
static tplvm_result tplvm__asf_channels(tplvm__asfp *P, tplvm_joint *j) {
  tplvm__tok *k = &P->R.k;
  unsigned used = 0;
  j->n_channels = 0;
  while (tplvm__asf_word(k, 0)) {
    int c = tplvm__asf_channel(k);
    if (c < 0)
      return TPLVM__ASF_FAIL(P, tplvm__asf_is_ci(k, "l") ? "dof l (bone stretch) is not supported"
                                                         : "unknown channel (tx ty tz rx ry rz)");
    if (used & (1u << c)) return TPLVM__ASF_FAIL(P, "a channel is listed twice");
    used |= 1u << c;
    j->channel[j->n_channels++] = (tplvm_channel)c;
  }
  if (!j->n_channels) return TPLVM__ASF_FAIL(P, "no channel listed");
  return TPLVM_OK;
}

static int tplvm__asf_limit_value(const tplvm__tok *k, double *v) {
  if (tplvm__asf_is_ci(k, "inf") || tplvm__asf_is_ci(k, "+inf")) {
    *v = HUGE_VAL;
    return 1;
  }
  if (tplvm__asf_is_ci(k, "-inf")) {
    *v = -HUGE_VAL;
    return 1;
  }
  return tplvm__tok_number(k, v);
}

/* limits (min max) ...: pairs on this line and on the following lines that start with '(' */
static tplvm_result tplvm__asf_limits(tplvm__asfp *P, tplvm__asf_bone *bn) {
  tplvm__tok *k = &P->R.k;
  int n = 0, i;
  bn->lim_line = k->tline;
  for (;;) {
    if (!tplvm__asf_word(k, 1)) {
      tplvm__asf_rd save = P->R;
      if (!tplvm__asf_line(&P->R) || P->R.k.t[0] != '(') {
        P->R = save;
        break;
      }
      k->p = k->t; /* read the line again with '(' split off */
      continue;
    }
    if (!tplvm__tok_is(k, "(")) return TPLVM__ASF_FAIL(P, "limits: '(' expected");
    if (n == 6) return TPLVM__ASF_FAIL(P, "limits: more pairs than channels");
    for (i = 0; i < 2; ++i)
      if (!tplvm__asf_word(k, 1) || !tplvm__asf_limit_value(k, &bn->j.limits[n][i]))
        return TPLVM__ASF_FAIL(P, "limits: a number (or inf) expected");
    if (!tplvm__asf_word(k, 1) || !tplvm__tok_is(k, ")"))
      return TPLVM__ASF_FAIL(P, "limits: ')' expected");
    n++;
  }
  if (!n) return TPLVM__ASF_FAIL(P, "limits: (min max) pairs expected");
  bn->n_limits = n;
  return TPLVM_OK;
}

static tplvm_result tplvm__asf_units(tplvm__asfp *P) {
  tplvm__tok *k = &P->R.k;
  double v;
  if (tplvm__tok_is(k, "length")) {
    tplvm_result r = tplvm__asf_nums(P, &v, 1, "length needs a number");
    if (r < 0) return r;
    if (!(v > 0.0)) return TPLVM__ASF_FAIL(P, "the length unit must be positive");
    P->unit = v;
  } else if (tplvm__tok_is(k, "angle")) {
    if (!tplvm__asf_word(k, 0)) return TPLVM__ASF_FAIL(P, "angle needs deg or rad");
    if (tplvm__asf_is_ci(k, "deg"))
      P->rad = 0;
    else if (tplvm__asf_is_ci(k, "rad"))
      P->rad = 1;
    else
      return TPLVM__ASF_FAIL(P, "angle needs deg or rad");
    if (tplvm__asf_word(k, 0)) return TPLVM__ASF_FAIL(P, "unexpected text after the values");
  } else if (tplvm__tok_is(k, "mass")) {
    return tplvm__asf_nums(P, &v, 1, "mass needs a number");
  } /* other units are not used */
  return TPLVM_OK;
}

static tplvm_result tplvm__asf_root(tplvm__asfp *P) {
  tplvm__tok *k = &P->R.k;
  tplvm__asf_bone *rt = &P->b[0];
  unsigned bit;
  if (tplvm__tok_is(k, "order"))
    bit = TPLVM__ASF_ORDER;
  else if (tplvm__tok_is(k, "axis"))
    bit = TPLVM__ASF_AXIS;
  else if (tplvm__tok_is(k, "position"))
    bit = TPLVM__ASF_POS;
  else if (tplvm__tok_is(k, "orientation"))
    bit = TPLVM__ASF_ORIENT;
  else
    return TPLVM__ASF_FAIL(P, "unknown keyword in :root (order, axis, position, orientation)");
  if (rt->seen & bit) return TPLVM__ASF_FAIL(P, "a keyword is given twice in :root");
  rt->seen |= bit;
  switch (bit) {
    case TPLVM__ASF_ORDER: return tplvm__asf_channels(P, &rt->j);
    case TPLVM__ASF_AXIS: return tplvm__asf_ord(P, rt->ord, "root axis needs an order such as XYZ");
    case TPLVM__ASF_POS: {
      tplvm_result r = tplvm__asf_nums(P, P->pos, 3, "position needs three numbers");
      if (r == TPLVM_OK && !tplvm__offset_ok(P->pos))
        return TPLVM__ASF_FAIL(P, "the root position exceeds 1e300");
      return r;
    }
    default: return tplvm__asf_nums(P, rt->ang, 3, "orientation needs three numbers");
  }
}

/* one line of :bonedata; *cur the bone being read (0: between bones) */
static tplvm_result tplvm__asf_bone_line(tplvm__asfp *P, int *cur) {
  static const char *const kw[9] = {"id",  "name",   "direction", "length", "axis",
                                    "dof", "limits", "bodymass",  "cofmass"};
  tplvm__tok *k = &P->R.k;
  tplvm__asf_bone *bn;
  unsigned bit = 0;
  int i, where = 0;
  tplvm_result r;
  if (!*cur) {
    if (!tplvm__tok_is(k, "begin")) return TPLVM__ASF_FAIL(P, "'begin' expected in :bonedata");
    if (tplvm__asf_word(k, 0)) return TPLVM__ASF_FAIL(P, "unexpected text after 'begin'");
    if (P->nb >= TPLVM_MAX_JOINTS) return TPLVM__ASF_FAIL(P, "too many bones");
    if (P->nb == P->cap) { /* grow by doubling, up to TPLVM_MAX_JOINTS */
      int nc = 2 * P->cap < TPLVM_MAX_JOINTS ? 2 * P->cap : TPLVM_MAX_JOINTS;
      tplvm__asf_bone *nbs = (tplvm__asf_bone *)tplvm__alloc(P->ctx, (size_t)nc * sizeof *nbs);
      if (!nbs) return TPLVM_ERR_OUT_OF_MEMORY;
      memcpy(nbs, P->b, (size_t)P->nb * sizeof *nbs);
      tplvm__free(P->ctx, P->b);
      P->b = nbs;
      P->cap = nc;
    }
    bn = &P->b[P->nb];
    memset(bn, 0, sizeof *bn);
    tplvm__joint_init(&bn->j, -1);
    bn->parent = bn->child = bn->last = bn->next = bn->out = -1;
    bn->ord[0] = 0;
    bn->ord[1] = 1;
    bn->ord[2] = 2;
    bn->line = k->tline;
    *cur = P->nb++;
    return TPLVM_OK;
  }
  bn = &P->b[*cur];
  if (tplvm__tok_is(k, "end")) {
    if (tplvm__asf_word(k, 0)) return TPLVM__ASF_FAIL(P, "unexpected text after 'end'");
    if (!(bn->seen & TPLVM__ASF_NAME)) return TPLVM__ASF_FAIL(P, "a bone needs a name");
    if (!(bn->seen & TPLVM__ASF_DIR)) return TPLVM__ASF_FAIL(P, "a bone needs a direction");
    if (!(bn->seen & TPLVM__ASF_LEN)) return TPLVM__ASF_FAIL(P, "a bone needs a length");
    if (bn->n_limits && bn->n_limits != bn->j.n_channels)
      return tplvm__asf_fail(&P->err, bn->lim_line, "limits must give one (min max) pair per dof");
    *cur = 0;
    return TPLVM_OK;
  }
  if (tplvm__tok_is(k, "begin")) return TPLVM__ASF_FAIL(P, "'end' missing before 'begin'");
  for (i = 0; i < 9; ++i)
    if (tplvm__tok_is(k, kw[i])) bit = 1u << i;
  if (!bit)
    return TPLVM__ASF_FAIL(
        P, "unknown keyword in a bone (id, name, direction, length, axis, dof, limits)");
  if (bn->seen & bit) return TPLVM__ASF_FAIL(P, "a keyword is given twice in one bone");
  bn->seen |= bit;
  switch (bit) {
    case TPLVM__ASF_ID: {
      double id;
      return tplvm__asf_nums(P, &id, 1, "id needs a number");
    }
    case TPLVM__ASF_NAME:
      if (!tplvm__asf_word(k, 0)) return TPLVM__ASF_FAIL(P, "name needs a name");
      if (k->n >= TPLVM_JOINT_NAME)
        return TPLVM__ASF_FAIL(P, "a bone name is longer than 63 characters");
      if (tplvm__asf_find_bone(P, k, &where) >= 0)
        return TPLVM__ASF_FAIL(P, tplvm__tok_is(k, "root") ? "a bone may not be called root"
                                                           : "two bones have one name");
      memcpy(bn->j.name, k->t, k->n);
      P->slot[where] = *cur + 1;
      bn->line = k->tline;
      if (tplvm__asf_word(k, 0)) return TPLVM__ASF_FAIL(P, "unexpected text after the name");
      return TPLVM_OK;
    case TPLVM__ASF_DIR: return tplvm__asf_nums(P, bn->dir, 3, "direction needs three numbers");
    case TPLVM__ASF_LEN:
      if ((r = tplvm__asf_nums(P, &bn->len, 1, "length needs a number")) < 0) return r;
      if (bn->len < 0.0) return TPLVM__ASF_FAIL(P, "a bone length must not be negative");
      return TPLVM_OK;
    case TPLVM__ASF_AXIS:
      for (i = 0; i < 3; ++i)
        if (!tplvm__asf_word(k, 0) || !tplvm__tok_number(k, &bn->ang[i]))
          return TPLVM__ASF_FAIL(P, "axis needs three angles and an order such as XYZ");
      return tplvm__asf_ord(P, bn->ord, "axis needs three angles and an order such as XYZ");
    case TPLVM__ASF_DOF: return tplvm__asf_channels(P, &bn->j);
    case TPLVM__ASF_LIM: return tplvm__asf_limits(P, bn);
    default: return TPLVM_OK; /* bodymass, cofmass: not used */
  }
}

/* one line of :hierarchy; *h 1: 'begin' expected, 2: inside, 3: after 'end' */
static tplvm_result tplvm__asf_hier_line(tplvm__asfp *P, int *h) {
  tplvm__tok *k = &P->R.k;
  int parent, child, a, n = 0;
  if (*h == 3) return TPLVM__ASF_FAIL(P, "text after the hierarchy's 'end'");
  if (*h == 1 || tplvm__tok_is(k, "end")) {
    if (*h == 1 && !tplvm__tok_is(k, "begin"))
      return TPLVM__ASF_FAIL(P, "'begin' expected after :hierarchy");
    if (tplvm__asf_word(k, 0)) return TPLVM__ASF_FAIL(P, "unexpected text after 'begin' or 'end'");
    ++*h;
    return TPLVM_OK;
  }
  if ((parent = tplvm__asf_find_bone(P, k, NULL)) < 0)
    return TPLVM__ASF_FAIL(P, "the hierarchy names a bone that :bonedata lacks");
  while (tplvm__asf_word(k, 0)) {
    tplvm__asf_bone *c;
    if ((child = tplvm__asf_find_bone(P, k, NULL)) < 0)
      return TPLVM__ASF_FAIL(P, "the hierarchy names a bone that :bonedata lacks");
    if (child == 0) return TPLVM__ASF_FAIL(P, "the root cannot be a child");
    c = &P->b[child];
    if (c->parent >= 0) return TPLVM__ASF_FAIL(P, "a bone has two parents");
    for (a = parent; a >= 0; a = P->b[a].parent) /* no cycle so far: this ends */
      if (a == child) return TPLVM__ASF_FAIL(P, "the hierarchy has a cycle");
    c->parent = parent;
    if (P->b[parent].last < 0)
      P->b[parent].child = child;
    else
      P->b[P->b[parent].last].next = child;
    P->b[parent].last = child;
    n++;
  }
  if (!n) return TPLVM__ASF_FAIL(P, "a hierarchy line names a parent, then its children");
  return TPLVM_OK;
}

enum {
  TPLVM__ASF_S_NONE,
  TPLVM__ASF_S_SKIP,
  TPLVM__ASF_S_UNITS,
  TPLVM__ASF_S_ROOT,
  TPLVM__ASF_S_BONES,
  TPLVM__ASF_S_HIER
};

static tplvm_result tplvm__asf_run(tplvm__asfp *P) {
  tplvm__tok *k = &P->R.k;
  int sec = TPLVM__ASF_S_NONE, have_root = 0, have_bones = 0, hier = 0, cur = 0, i;
  tplvm_result r = TPLVM_OK;
  while (r == TPLVM_OK && tplvm__asf_line(&P->R)) {
    if (k->t[0] == ':') {
      if (cur) return TPLVM__ASF_FAIL(P, "a bone lacks its 'end'");
      if (hier == 1) return TPLVM__ASF_FAIL(P, "'begin' expected after :hierarchy");
      if (hier == 2) return TPLVM__ASF_FAIL(P, ":hierarchy lacks its 'end'");
      if (tplvm__tok_is(k, ":units")) {
        sec = TPLVM__ASF_S_UNITS;
      } else if (tplvm__tok_is(k, ":root")) {
        if (have_root) return TPLVM__ASF_FAIL(P, "a second :root");
        have_root = 1;
        sec = TPLVM__ASF_S_ROOT;
      } else if (tplvm__tok_is(k, ":bonedata")) {
        if (have_bones) return TPLVM__ASF_FAIL(P, "a second :bonedata");
        have_bones = 1;
        sec = TPLVM__ASF_S_BONES;
      } else if (tplvm__tok_is(k, ":hierarchy")) {
        if (hier) return TPLVM__ASF_FAIL(P, "a second :hierarchy");
        if (!have_bones) return TPLVM__ASF_FAIL(P, ":hierarchy before :bonedata");
        hier = 1;
        sec = TPLVM__ASF_S_HIER;
      } else { /* :version, :name, :documentation, :skin, ...: their lines are not used */
        sec = TPLVM__ASF_S_SKIP;
      }
      continue;
    }
    switch (sec) {
      case TPLVM__ASF_S_NONE:
        return TPLVM__ASF_FAIL(P, "a section keyword (:version, :units, :root, ...) expected");
      case TPLVM__ASF_S_SKIP: break;
      case TPLVM__ASF_S_UNITS: r = tplvm__asf_units(P); break;
      case TPLVM__ASF_S_ROOT: r = tplvm__asf_root(P); break;
      case TPLVM__ASF_S_BONES: r = tplvm__asf_bone_line(P, &cur); break;
      default: r = tplvm__asf_hier_line(P, &hier); break;
    }
  }
  if (r < 0) return r;
  if (cur) return TPLVM__ASF_FAIL(P, "a bone lacks its 'end'");
  if (hier == 1) return TPLVM__ASF_FAIL(P, "'begin' expected after :hierarchy");
  if (hier == 2) return TPLVM__ASF_FAIL(P, ":hierarchy lacks its 'end'");
  if (!have_root) return TPLVM__ASF_FAIL(P, "no :root section");
  if (!have_bones) return TPLVM__ASF_FAIL(P, "no :bonedata section");
  if (P->nb > 1 && !hier) return TPLVM__ASF_FAIL(P, "no :hierarchy section");
  for (i = 1; i < P->nb; ++i)
    if (P->b[i].parent < 0)
      return tplvm__asf_fail(&P->err, P->b[i].line, "a bone is not in the hierarchy");
  for (i = 1; i < P->nb; ++i) { /* the offsets the skeleton will carry: direction * length */
    double o[3];
    int c;
    for (c = 0; c < 3; ++c) o[c] = P->b[i].dir[c] * P->b[i].len;
    if (!tplvm__offset_ok(o))
      return tplvm__asf_fail(&P->err, P->b[i].line,
                             "a bone's direction times its length exceeds 1e300");
  }
  return TPLVM_OK;
}

/* The result: joints depth first (children as the hierarchy lists them), no frames. */
static tplvm_result tplvm__asf_build(tplvm__asfp *P, tplvm_motion **out) {
  tplvm_motion *m = (tplvm_motion *)tplvm__alloc(P->ctx, sizeof *m);
  int i = 0, n = 0, nch = 0, c;
  if (!m) return TPLVM_ERR_OUT_OF_MEMORY;
  memset(m, 0, sizeof *m);
  if (P->ctx) m->ctx = *P->ctx;
  m->joints = (tplvm_joint *)tplvm__alloc(P->ctx, (size_t)P->nb * sizeof(tplvm_joint));
  m->motion = (double *)tplvm__alloc(P->ctx, sizeof(double));
  if (!m->joints || !m->motion) {
    tplvm_motion_destroy(m);
    return TPLVM_ERR_OUT_OF_MEMORY;
  }
  m->motion[0] = 0.0;
  m->frame_time = 1.0 / 120.0;
  m->length_unit = P->unit;
  m->metres_per_unit = 0.0254 / P->unit;
  for (;;) { /* pre-order walk over child and next links */
    tplvm__asf_bone *bn = &P->b[i];
    tplvm_joint *jt = &m->joints[n];
    bn->out = n++;
    *jt = bn->j;
    jt->parent = bn->parent < 0 ? -1 : P->b[bn->parent].out;
    for (c = 0; c < 3; ++c) {
      if (i == 0)
        jt->offset[c] = P->pos[c];
      else if (bn->parent == 0)
        jt->offset[c] = 0.0;
      else
        jt->offset[c] = P->b[bn->parent].dir[c] * P->b[bn->parent].len;
    }
    tplvm__asf_axis(bn->ang, bn->ord, P->rad, jt->axis);
    jt->rot_reversed = 1;
    jt->first_channel = nch;
    nch += jt->n_channels;
    if (P->rad)
      for (c = 0; c < jt->n_channels; ++c)
        if (jt->channel[c] >= TPLVM_CH_XROT) {
          jt->limits[c][0] *= TPLVM__ASF_RAD2DEG;
          jt->limits[c][1] *= TPLVM__ASF_RAD2DEG;
        }
    if (i != 0 && bn->child < 0) {
      jt->has_end = 1;
      for (c = 0; c < 3; ++c) jt->end_offset[c] = bn->dir[c] * bn->len;
    }
    if (bn->child >= 0) {
      i = bn->child;
    } else {
      while (i != 0 && P->b[i].next < 0) i = P->b[i].parent;
      if (i == 0) break;
      i = P->b[i].next;
    }
  }
  m->n_joints = n;
  m->n_channels = nch;
  *out = m;
  return TPLVM_OK;
}

TPLVM_DEF tplvm_result tplvm_asf_load(const tplvm_context *ctx, const char *text, size_t len,
                                      tplvm_motion **out, tplvm_parse_info *err) {
  tplvm__asfp P;
  tplvm_motion *m = NULL;
  tplvm_result r;
  if (!text || !out) return TPLVM__FAIL(ctx, TPLVM_ERR_NULL_ARGUMENT, "asf_load: text or out NULL");
  memset(&P, 0, sizeof P);
  P.ctx = ctx;
  P.R.p = text;
  P.R.end = text + len;
  P.R.line = 1;
  P.unit = 1.0;
  P.err.what = "";
  P.cap = 16;
  P.slot = (int *)tplvm__alloc(ctx, TPLVM__ASF_SLOTS * sizeof(int));
  P.b = (tplvm__asf_bone *)tplvm__alloc(ctx, (size_t)P.cap * sizeof(tplvm__asf_bone));
  if (!P.slot || !P.b) {
    r = TPLVM_ERR_OUT_OF_MEMORY;
  } else {
    tplvm__asf_bone *rt = &P.b[0];
    int where = 0;
    memset(P.slot, 0, TPLVM__ASF_SLOTS * sizeof(int));
    memset(rt, 0, sizeof *rt);
    tplvm__joint_init(&rt->j, -1);
    memcpy(rt->j.name, "root", 5);
    rt->parent = rt->child = rt->last = rt->next = rt->out = -1;
    rt->ord[0] = 0;
    rt->ord[1] = 1;
    rt->ord[2] = 2;
    P.nb = 1;
    tplvm__asf_find(P.slot, rt->j.name, sizeof(tplvm__asf_bone), "root", 4, &where);
    P.slot[where] = 1;
    r = tplvm__asf_run(&P);
    if (r == TPLVM_OK) r = tplvm__asf_build(&P, &m);
  }
  tplvm__free(ctx, P.slot);
  tplvm__free(ctx, P.b);
  if (r < 0) {
    if (err) *err = P.err;
    return TPLVM__FAIL(ctx, r, "asf: parse");
  }
  if (err) {
    err->line = 0;
    err->what = "";
  }
  *out = m;
  return TPLVM_OK;
}

/* ---- AMC ---------------------------------------------------------------------------------- */

typedef struct tplvm__amcp {
  const tplvm_motion *s;
  const tplvm_context *ctx; /* the caller's: frames are the result's, allocated from it */
  tplvm__asf_rd R;
  int *slot, *stamp;             /* name index over s->joints; per joint the last frame naming it */
  double *v;                     /* fcap frames x n_channels */
  size_t fcap, maxf;             /* maxf: more frames than the input can hold values for */
  int nf, rad, need, got, fline; /* joints with channels, named so far in the current frame */
  tplvm_parse_info err;
} tplvm__amcp;

#define TPLVM__AMC_FAIL(P, what) tplvm__asf_fail(&(P)->err, (P)->R.k.tline, (what))

/* a line that is one unsigned integer alone: a frame number (*num -1 past nine digits) */
static int tplvm__amc_frame_line(const tplvm__tok *k, long *num) {
  tplvm__tok t = *k;
  size_t i;
  long v = 0;
  for (i = 0; i < k->n; ++i) {
    if (k->t[i] < '0' || k->t[i] > '9') return 0;
    if (i < 9) v = v * 10 + (k->t[i] - '0');
  }
  if (tplvm__asf_word(&t, 0)) return 0;
  *num = k->n > 9 ? -1 : v; /* -1: never the next frame's number */
  return 1;
}

static tplvm_result tplvm__amc_frame(tplvm__amcp *P, long num) {
  size_t nch = (size_t)P->s->n_channels;
  if (P->nf && P->got < P->need)
    return tplvm__asf_fail(&P->err, P->fline, "a frame lacks a bone that has dof");
  if (num != (long)P->nf + 1)
    return TPLVM__AMC_FAIL(P, "frames must be numbered 1, 2, 3, ... in order");
  if (nch && (size_t)P->nf >= P->fcap) { /* grow by doubling, bounded by the input */
    size_t nc = P->fcap ? 2 * P->fcap : 16;
    double *nv;
    if (nc > P->maxf) nc = P->maxf;
    if (nc < (size_t)P->nf + 1) nc = (size_t)P->nf + 1;
    if (nc > (size_t)-1 / sizeof(double) / nch) return TPLVM_ERR_OUT_OF_MEMORY;
    nv = (double *)tplvm__alloc(P->ctx, nc * nch * sizeof(double));
    if (!nv) return TPLVM_ERR_OUT_OF_MEMORY;
    if (P->v) memcpy(nv, P->v, (size_t)P->nf * nch * sizeof(double));
    tplvm__free(P->ctx, P->v);
    P->v = nv;
    P->fcap = nc;
  }
  P->nf++;
  P->got = 0;
  P->fline = P->R.k.tline;
  return TPLVM_OK;
}

static tplvm_result tplvm__amc_bone(tplvm__amcp *P) {
  tplvm__tok *k = &P->R.k;
  const tplvm_joint *jt;
  double *row, x;
  int j, c;
  if (!P->nf) return TPLVM__AMC_FAIL(P, "bone values before the first frame number");
  j = tplvm__asf_find(P->slot, (const char *)P->s->joints + offsetof(tplvm_joint, name),
                      sizeof(tplvm_joint), k->t, k->n, NULL);
  if (j < 0) return TPLVM__AMC_FAIL(P, "a bone the skeleton does not have");
  if (P->stamp[j] == P->nf) return TPLVM__AMC_FAIL(P, "a bone is named twice in one frame");
  P->stamp[j] = P->nf;
  jt = &P->s->joints[j];
  row = P->v ? P->v + (size_t)(P->nf - 1) * (size_t)P->s->n_channels + jt->first_channel : NULL;
  for (c = 0; tplvm__asf_word(k, 0); ++c) {
    if (c == jt->n_channels) return TPLVM__AMC_FAIL(P, "more values than the bone's dof");
    if (!tplvm__tok_number(k, &x)) return TPLVM__AMC_FAIL(P, "a number expected");
    if (P->rad && jt->channel[c] >= TPLVM_CH_XROT) {
      x *= TPLVM__ASF_RAD2DEG;
      if (!(fabs(x) <= DBL_MAX)) return TPLVM__AMC_FAIL(P, "an angle is too large");
    }
    row[c] = x;
  }
  if (c < jt->n_channels) return TPLVM__AMC_FAIL(P, "fewer values than the bone's dof");
  if (jt->n_channels) P->got++;
  return TPLVM_OK;
}

static tplvm_result tplvm__amc_run(tplvm__amcp *P) {
  tplvm__tok *k = &P->R.k;
  tplvm_result r = TPLVM_OK;
  long num;
  while (r == TPLVM_OK && tplvm__asf_line(&P->R)) {
    if (k->t[0] == ':') {
      if (P->nf) return TPLVM__AMC_FAIL(P, "a ':' keyword after the first frame");
      if (tplvm__asf_is_ci(k, ":RADIANS"))
        P->rad = 1;
      else if (tplvm__asf_is_ci(k, ":DEGREES"))
        P->rad = 0;
      /* others (:FULLY-SPECIFIED, ...) are not used */
    } else if (tplvm__amc_frame_line(k, &num)) {
      r = tplvm__amc_frame(P, num);
    } else {
      r = tplvm__amc_bone(P);
    }
  }
  if (r == TPLVM_OK && P->nf && P->got < P->need)
    r = tplvm__asf_fail(&P->err, P->fline, "a frame lacks a bone that has dof");
  return r;
}

TPLVM_DEF tplvm_result tplvm_amc_load(const tplvm_context *ctx, const tplvm_motion *s,
                                      const char *text, size_t len, tplvm_motion **out,
                                      tplvm_parse_info *err) {
  tplvm__amcp P;
  tplvm_motion *m = NULL;
  tplvm_result r = TPLVM_OK;
  int j, c;
  if (!s || !text || !out || !s->joints)
    return TPLVM__FAIL(ctx, TPLVM_ERR_NULL_ARGUMENT, "amc_load: skeleton, text or out");
  if (s->n_joints < 1 || s->n_joints > TPLVM_MAX_JOINTS || s->n_channels < 0 ||
      s->n_channels > 6 * TPLVM_MAX_JOINTS)
    return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_SIZE, "amc_load: skeleton sizes");
  for (j = 0; j < s->n_joints; ++j) { /* the channel layout must be sound to write into */
    const tplvm_joint *jt = &s->joints[j];
    if (jt->n_channels < 0 || jt->n_channels > 6 || jt->first_channel < 0 ||
        jt->first_channel > s->n_channels - jt->n_channels ||
        !memchr(jt->name, 0, TPLVM_JOINT_NAME))
      return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_SIZE, "amc_load: skeleton channel layout");
    for (c = 0; c < jt->n_channels; ++c)
      if ((int)jt->channel[c] < 0 || (int)jt->channel[c] >= TPLVM_CH_COUNT)
        return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_SIZE, "amc_load: skeleton channel layout");
  }
  memset(&P, 0, sizeof P);
  P.s = s;
  P.ctx = ctx;
  P.R.p = text;
  P.R.end = text + len;
  P.R.line = 1;
  P.err.what = "";
  P.maxf = s->n_channels ? (len / 2 + 1) / (size_t)s->n_channels + 1 : 0;
  P.slot = (int *)tplvm__alloc(ctx, (TPLVM__ASF_SLOTS + (size_t)s->n_joints) * sizeof(int));
  if (!P.slot) {
    r = TPLVM_ERR_OUT_OF_MEMORY;
  } else {
    memset(P.slot, 0, (TPLVM__ASF_SLOTS + (size_t)s->n_joints) * sizeof(int));
    P.stamp = P.slot + TPLVM__ASF_SLOTS;
    for (j = 0; r == TPLVM_OK && j < s->n_joints; ++j) { /* names are keys: each once */
      const char *nm = s->joints[j].name;
      int where = 0;
      if (tplvm__asf_find(P.slot, (const char *)s->joints + offsetof(tplvm_joint, name),
                          sizeof(tplvm_joint), nm, strlen(nm), &where) >= 0)
        r = TPLVM__FAIL(ctx, TPLVM_ERR_JOINT_NAME,
                        "amc_load: two joints of the skeleton have one name");
      P.slot[where] = j + 1;
      if (s->joints[j].n_channels) P.need++;
    }
    if (r == TPLVM_OK) r = tplvm__amc_run(&P);
  }
  if (r == TPLVM_OK) {
    m = (tplvm_motion *)tplvm__alloc(ctx, sizeof *m);
    if (!m) {
      r = TPLVM_ERR_OUT_OF_MEMORY;
    } else {
      memset(m, 0, sizeof *m);
      if (ctx) m->ctx = *ctx;
      m->joints = (tplvm_joint *)tplvm__alloc(ctx, (size_t)s->n_joints * sizeof(tplvm_joint));
      if (P.v) {
        m->motion = P.v;
        P.v = NULL;
      } else if ((m->motion = (double *)tplvm__alloc(ctx, sizeof(double))) != NULL) {
        m->motion[0] = 0.0; /* no values: one zero, never NULL */
      }
      if (!m->joints || !m->motion) {
        tplvm_motion_destroy(m);
        m = NULL;
        r = TPLVM_ERR_OUT_OF_MEMORY;
      } else {
        memcpy(m->joints, s->joints, (size_t)s->n_joints * sizeof(tplvm_joint));
        m->n_joints = s->n_joints;
        m->n_channels = s->n_channels;
        m->n_frames = P.nf;
        m->frame_time = 1.0 / 120.0;
        m->length_unit = s->length_unit;
        m->metres_per_unit = s->metres_per_unit;
      }
    }
  }
  tplvm__free(ctx, P.slot);
  tplvm__free(ctx, P.v);
  if (r < 0) {
    if (err) *err = P.err;
    return r == TPLVM_ERR_JOINT_NAME
               ? r /* logged where found */
               : TPLVM__FAIL(ctx, r, r == TPLVM_ERR_PARSE ? "amc_load: parse" : "amc_load");
  }
  if (err) {
    err->line = 0;
    err->what = "";
  }
  *out = m;
  return TPLVM_OK;
}

#ifndef TPLVM_NO_STDIO
TPLVM_DEF tplvm_result tplvm_asf_load_file(const tplvm_context *ctx, const char *path,
                                           tplvm_motion **out, tplvm_parse_info *err) {
  char *buf = NULL;
  size_t len = 0;
  tplvm_result r;
  if (!path || !out)
    return TPLVM__FAIL(ctx, TPLVM_ERR_NULL_ARGUMENT, "asf_load_file: path or out NULL");
  if ((r = tplvm__read_file(ctx, path, &buf, &len)) < 0)
    return TPLVM__FAIL(ctx, r, "asf: read file");
  r = tplvm_asf_load(ctx, buf, len, out, err);
  tplvm__free(ctx, buf);
  return r;
}

TPLVM_DEF tplvm_result tplvm_amc_load_file(const tplvm_context *ctx, const tplvm_motion *skeleton,
                                           const char *path, tplvm_motion **out,
                                           tplvm_parse_info *err) {
  char *buf = NULL;
  size_t len = 0;
  tplvm_result r;
  if (!skeleton || !path || !out)
    return TPLVM__FAIL(ctx, TPLVM_ERR_NULL_ARGUMENT, "amc: skeleton, path or out");
  if ((r = tplvm__read_file(ctx, path, &buf, &len)) < 0)
    return TPLVM__FAIL(ctx, r, "amc: read file");
  r = tplvm_amc_load(ctx, skeleton, buf, len, out, err);
  tplvm__free(ctx, buf);
  return r;
}
#endif

/* ============================================================================================
   >>impl-fk   forward kinematics, Euler angles, ASF to BVH conversion
   ============================================================================================ */

/* The joint's rotation channels in composition order: axes ax[] and data indices at[]
   (E = R_ax[0] R_ax[1] ..., the first outermost). Returns their count. */
static int tplvm__joint_rots(const tplvm_joint *j, int *ax, int *at) {
  int c, n = 0;
  for (c = 0; c < j->n_channels; ++c)
    if (j->channel[c] >= TPLVM_CH_XROT) {
      ax[n] = (int)j->channel[c] - TPLVM_CH_XROT;
      at[n++] = j->first_channel + c;
    }
  if (j->rot_reversed)
    for (c = 0; c < n / 2; ++c) {
      int t = ax[c];
      ax[c] = ax[n - 1 - c];
      ax[n - 1 - c] = t;
      t = at[c];
      at[c] = at[n - 1 - c];
      at[n - 1 - c] = t;
    }
  return n;
}

/* L = C E C^T, the joint's rotation relative to its parent, and t, its position channels. */
static void tplvm__joint_local(const tplvm_joint *j, const double *frame, double *l, double *t) {
  int ax[6], at[6], n, c;
  double e[9] = {1, 0, 0, 0, 1, 0, 0, 0, 1}, r[9];
  n = tplvm__joint_rots(j, ax, at);
  for (c = 0; c < n; ++c) {
    tplvm__rot1(ax[c], frame[at[c]], r);
    tplvm__m3mul(e, r, e);
  }
  tplvm__m3mul(j->axis, e, l);
  tplvm__m3mul_bt(l, j->axis, l);
  t[0] = t[1] = t[2] = 0.0;
  for (c = 0; c < j->n_channels; ++c)
    if (j->channel[c] <= TPLVM_CH_ZPOS) t[j->channel[c]] += frame[j->first_channel + c];
}

/* Forward kinematics of a checked skeleton (the public tplvm_fk validates, then calls this;
   the animation objective calls it directly, its skeleton checked once). */
static void tplvm__fk_run(const tplvm_motion *m, const double *frame, double *pos, double *rot) {
  int j, c;
  for (j = 0; j < m->n_joints; ++j) {
    const tplvm_joint *jt = &m->joints[j];
    double l[9], t[3], o[3];
    tplvm__joint_local(jt, frame, l, t);
    for (c = 0; c < 3; ++c) o[c] = jt->offset[c] + t[c];
    if (jt->parent < 0) {
      memcpy(rot + 9 * j, l, sizeof l);
      memcpy(pos + 3 * j, o, sizeof o);
    } else {
      const double *rp = rot + 9 * jt->parent, *pp = pos + 3 * jt->parent;
      tplvm__m3mul(rp, l, rot + 9 * j);
      tplvm__m3vec(rp, o, pos + 3 * j);
      for (c = 0; c < 3; ++c) pos[3 * j + c] += pp[c];
    }
  }
}

/* The end site of joint j (which has one) from tplvm__fk_run's pos and rot. */
static void tplvm__fk_end_run(const tplvm_motion *m, const double *pos, const double *rot, int j,
                              double *end) {
  int c;
  tplvm__m3vec(rot + 9 * j, m->joints[j].end_offset, end);
  for (c = 0; c < 3; ++c) end[c] += pos[3 * j + c];
}

TPLVM_DEF tplvm_result tplvm_fk(const tplvm_motion *m, const tplvm_real *frame, tplvm_real *pos,
                                tplvm_real *rot) {
  tplvm_result r = tplvm__skel_check(m);
  if (r < 0) return TPLVM__FAIL(TPLVM__CTX(m), r, "fk: skeleton");
  if (!frame || !pos || !rot)
    return TPLVM__FAIL(TPLVM__CTX(m), TPLVM_ERR_NULL_ARGUMENT, "fk: frame or pos or rot NULL");
  if (!tplvm__all_finite(frame, (size_t)m->n_channels))
    return TPLVM__FAIL(TPLVM__CTX(m), TPLVM_ERR_NOT_FINITE, "fk: frame not finite");
  tplvm__fk_run(m, frame, pos, rot);
  return TPLVM_OK;
}

TPLVM_DEF tplvm_result tplvm_fk_end(const tplvm_motion *m, const tplvm_real *pos,
                                    const tplvm_real *rot, int j, tplvm_real *end) {
  tplvm_result r = tplvm__skel_check(m);
  if (r < 0) return TPLVM__FAIL(TPLVM__CTX(m), r, "fk_end: skeleton");
  if (!pos || !rot || !end)
    return TPLVM__FAIL(TPLVM__CTX(m), TPLVM_ERR_NULL_ARGUMENT, "fk_end: pos or rot or end NULL");
  if (j < 0 || j >= m->n_joints || !m->joints[j].has_end)
    return TPLVM__FAIL(TPLVM__CTX(m), TPLVM_ERR_NO_SUCH_JOINT, "fk_end: j");
  tplvm__fk_end_run(m, pos, rot, j, end);
  return TPLVM_OK;
}

/* Columns of joint i's position Jacobian from the channels of its ancestor-or-self a: a
   position channel moves it along R_parent e_axis; a rotation channel turns it about the world
   axis w = R_parent C A_1 .. A_m-1 e_m through joint a's position (dp = w x (p_i - p_a)). */
static void tplvm__fk_jac_joint(const tplvm_motion *m, const tplvm_real *frame,
                                const tplvm_real *pos, const tplvm_real *rot, int a,
                                const double *pi, double *jx, double *jy, double *jz) {
  static const double id[9] = {1, 0, 0, 0, 1, 0, 0, 0, 1};
  const tplvm_joint *jt = &m->joints[a];
  const double *rp = jt->parent < 0 ? id : rot + 9 * jt->parent;
  double mm[9], w[3], d[3], r1[9];
  int ax[6], at[6], n, c, k;
  for (c = 0; c < jt->n_channels; ++c)
    if (jt->channel[c] <= TPLVM_CH_ZPOS) {
      k = jt->first_channel + c;
      jx[k] += rp[0 * 3 + jt->channel[c]];
      jy[k] += rp[1 * 3 + jt->channel[c]];
      jz[k] += rp[2 * 3 + jt->channel[c]];
    }
  n = tplvm__joint_rots(jt, ax, at);
  if (!n) return;
  for (c = 0; c < 3; ++c) d[c] = pi[c] - pos[3 * a + c];
  tplvm__m3mul(rp, jt->axis, mm);
  for (c = 0; c < n; ++c) {
    w[0] = mm[0 * 3 + ax[c]];
    w[1] = mm[1 * 3 + ax[c]];
    w[2] = mm[2 * 3 + ax[c]];
    k = at[c];
    jx[k] += (w[1] * d[2] - w[2] * d[1]) * TPLVM__DEG;
    jy[k] += (w[2] * d[0] - w[0] * d[2]) * TPLVM__DEG;
    jz[k] += (w[0] * d[1] - w[1] * d[0]) * TPLVM__DEG;
    tplvm__rot1(ax[c], frame[at[c]], r1);
    tplvm__m3mul(mm, r1, mm);
  }
}

TPLVM_DEF tplvm_result tplvm_fk_jacobian(const tplvm_motion *m, const tplvm_real *frame,
                                         const tplvm_real *pos, const tplvm_real *rot, int n_sel,
                                         const int *sel, tplvm_real *jac, size_t ldj) {
  int s, a, k;
  tplvm_result r = tplvm__skel_check(m);
  if (r < 0) return TPLVM__FAIL(TPLVM__CTX(m), r, "fk_jacobian: skeleton");
  if (!frame || !pos || !rot || !sel || !jac)
    return TPLVM__FAIL(TPLVM__CTX(m), TPLVM_ERR_NULL_ARGUMENT,
                       "fk_jacobian: frame or pos or rot or sel or jac NULL");
  if (n_sel < 1)
    return TPLVM__FAIL(TPLVM__CTX(m), TPLVM_ERR_INVALID_SIZE, "fk_jacobian: n_sel < 1");
  if (ldj < (size_t)m->n_channels)
    return TPLVM__FAIL(TPLVM__CTX(m), TPLVM_ERR_INVALID_STRIDE, "fk_jacobian: ldj < n_channels");
  if (!tplvm__all_finite(frame, (size_t)m->n_channels) ||
      !tplvm__all_finite(pos, 3u * m->n_joints) || !tplvm__all_finite(rot, 9u * m->n_joints))
    return TPLVM__FAIL(TPLVM__CTX(m), TPLVM_ERR_NOT_FINITE, "fk_jacobian");
  for (s = 0; s < n_sel; ++s)
    if (sel[s] < 0 || sel[s] >= m->n_joints)
      return TPLVM__FAILI(TPLVM__CTX(m), TPLVM_ERR_NO_SUCH_JOINT, "fk_jacobian: sel entry", s);
  for (s = 0; s < n_sel; ++s) {
    double *jx = jac + (size_t)(3 * s) * ldj, *jy = jx + ldj, *jz = jy + ldj;
    for (k = 0; k < m->n_channels; ++k) jx[k] = jy[k] = jz[k] = 0.0;
    for (a = sel[s]; a >= 0; a = m->joints[a].parent)
      tplvm__fk_jac_joint(m, frame, pos, rot, a, pos + 3 * sel[s], jx, jy, jz);
  }
  return TPLVM_OK;
}

/* Euler angles (degrees) of R = R_ax[0](e0) R_ax[1](e1) R_ax[2](e2) for three distinct axes,
   the solution nearest ref (when not NULL) among the two and their 360-degree shifts. */
static void tplvm__euler(const double *r, const int *ax, const double *ref, double *e) {
  int i = ax[0], j = ax[1], k = ax[2], s, b, c;
  double sg = ((j - i + 3) % 3 == 1) ? 1.0 : -1.0, v = sg * r[i * 3 + k], sol[2][3],
         best = HUGE_VAL;
  double cm = hypot(r[i * 3 + i], r[i * 3 + j]); /* |cos e1|, accurate near the lock */
  b = 0;
  sol[0][1] = atan2(v, cm) / TPLVM__DEG;
  if (cm > 16.0 * DBL_EPSILON) {
    sol[0][0] = atan2(-sg * r[j * 3 + k], r[k * 3 + k]) / TPLVM__DEG;
    sol[0][2] = atan2(-sg * r[i * 3 + j], r[i * 3 + i]) / TPLVM__DEG;
  } else { /* gimbal lock: only e0 +- e2 is defined; put it all in e0 */
    sol[0][2] = 0.0;
    sol[0][0] = atan2(sg * r[k * 3 + j], r[j * 3 + j]) / TPLVM__DEG;
  }
  sol[1][0] = sol[0][0] + 180.0;
  sol[1][1] = 180.0 - sol[0][1];
  sol[1][2] = sol[0][2] + 180.0;
  for (s = 0; s < 2; ++s) {
    double dist = 0.0;
    for (c = 0; c < 3; ++c) {
      double base = ref ? ref[c] : 0.0;
      sol[s][c] -= 360.0 * floor((sol[s][c] - base) / 360.0 + 0.5);
      dist += (sol[s][c] - base) * (sol[s][c] - base);
    }
    if (dist < best) {
      best = dist;
      b = s;
    }
  }
  if (!ref) b = 0;
  memcpy(e, sol[b], 3 * sizeof(double));
}

/* A joint that BVH can hold as it is: no axis frame, BVH order, no rotation axis twice. */
static int tplvm__joint_bvh_ready(const tplvm_joint *j) {
  tplvm_channel ch[6];
  int src[6];
  double add[6];
  return tplvm__joint_plain(j) && tplvm__bvh_layout(j, TPLVM_BVH_PORTABLE, ch, src, add) >= 0;
}

TPLVM_DEF tplvm_result tplvm_motion_to_bvh(const tplvm_context *ctx, const tplvm_motion *m,
                                           tplvm_length_unit unit, tplvm_motion **out) {
  static const int zyx[3] = {2, 1, 0};
  tplvm_motion *b;
  tplvm_result r = tplvm__skel_check(m);
  int j, c, nc = 0, f;
  double sc = 1.0;
  if (r < 0) return TPLVM__FAIL(ctx, r, "motion_to_bvh: motion");
  if (!out || (m->n_frames > 0 && !m->motion))
    return TPLVM__FAIL(ctx, TPLVM_ERR_NULL_ARGUMENT, "motion_to_bvh: out or motion");
  if ((int)unit < 0 || unit >= TPLVM_UNIT_COUNT)
    return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_ENUM, "motion_to_bvh: unit");
  if (unit != TPLVM_UNIT_KEEP) {
    if (!(m->metres_per_unit > 0.0) || !(m->metres_per_unit <= DBL_MAX))
      return TPLVM__FAIL(ctx, TPLVM_ERR_UNKNOWN_UNIT, "motion_to_bvh: length unit");
    sc = m->metres_per_unit * (unit == TPLVM_UNIT_CENTIMETRES ? 100.0 : 1.0);
  }
  b = (tplvm_motion *)tplvm__alloc(ctx, sizeof *b);
  if (!b) return TPLVM__FAIL(ctx, TPLVM_ERR_OUT_OF_MEMORY, "motion_to_bvh: object");
  *b = *m;
  if (ctx)
    b->ctx = *ctx;
  else
    memset(&b->ctx, 0, sizeof b->ctx);
  b->motion = NULL;
  b->joints = (tplvm_joint *)tplvm__alloc(ctx, (size_t)m->n_joints * sizeof(tplvm_joint));
  if (!b->joints) {
    tplvm__free(ctx, b);
    return TPLVM__FAIL(ctx, TPLVM_ERR_OUT_OF_MEMORY, "motion_to_bvh: joints");
  }
  for (j = 0; j < m->n_joints; ++j) { /* position channels as they were, then Z Y X rotation */
    const tplvm_joint *s = &m->joints[j];
    tplvm_joint *d = &b->joints[j];
    int k = 0, nrot = 0;
    *d = *s;
    for (c = 0; c < 3; ++c) {
      d->offset[c] *= sc;
      d->end_offset[c] *= sc;
    }
    if (!tplvm__joint_bvh_ready(s)) {
      int npos = 0;
      for (c = 0; c < s->n_channels; ++c) {
        if (s->channel[c] <= TPLVM_CH_ZPOS)
          npos = 3; /* any position: all three, summed */
        else
          nrot++;
      }
      for (c = 0; c < npos; ++c) d->channel[k++] = (tplvm_channel)(TPLVM_CH_XPOS + c);
      if (nrot)
        for (c = 0; c < 3; ++c) d->channel[k++] = (tplvm_channel)(TPLVM_CH_XROT + zyx[c]);
      d->n_channels = k;
      memset(d->limits, 0, sizeof d->limits);
      memset(d->axis, 0, sizeof d->axis);
      d->axis[0] = d->axis[4] = d->axis[8] = 1.0;
      d->rot_reversed = 0;
    }
    d->first_channel = nc;
    nc += d->n_channels;
  }
  b->n_channels = nc;
  b->motion = (double *)tplvm__alloc(ctx, ((size_t)m->n_frames * nc + 1) * sizeof(double));
  if (!b->motion) {
    tplvm__free(ctx, b->joints);
    tplvm__free(ctx, b);
    return TPLVM__FAIL(ctx, TPLVM_ERR_OUT_OF_MEMORY, "motion_to_bvh: motion");
  }
  for (f = 0; f < m->n_frames; ++f) {
    const double *src = m->motion + (size_t)f * m->n_channels;
    double *dst = b->motion + (size_t)f * nc;
    for (j = 0; j < m->n_joints; ++j) {
      const tplvm_joint *s = &m->joints[j], *d = &b->joints[j];
      double l[9], t[3];
      int k = 0;
      if (tplvm__joint_bvh_ready(s)) {
        for (c = 0; c < s->n_channels; ++c)
          dst[d->first_channel + c] = src[s->first_channel + c] *
                                      (s->channel[c] <= TPLVM_CH_ZPOS ? sc : 1.0);
        continue;
      }
      tplvm__joint_local(s, src, l, t);
      if (d->n_channels && d->channel[0] == TPLVM_CH_XPOS)
        for (c = 0; c < 3; ++c) dst[d->first_channel + k++] = t[c] * sc;
      if (k == d->n_channels) continue;
      tplvm__euler(l, zyx, f ? dst + d->first_channel + k - nc : NULL, dst + d->first_channel + k);
    }
  }
  if (unit != TPLVM_UNIT_KEEP) {
    b->length_unit = 1.0;
    b->metres_per_unit = unit == TPLVM_UNIT_METRES ? 1.0 : 0.01;
  }
  *out = b;
  return TPLVM_OK;
}

TPLVM_DEF tplvm_result tplvm_motion_create(const tplvm_context *ctx, const tplvm_motion *sk, int T,
                                           const tplvm_real *ch, size_t ldc, double frame_time,
                                           tplvm_motion **out) {
  tplvm_motion *b;
  tplvm_result r = tplvm__skel_check(sk);
  int t;
  if (r < 0) return TPLVM__FAIL(ctx, r, "motion_create: skeleton");
  if (!ch || !out)
    return TPLVM__FAIL(ctx, TPLVM_ERR_NULL_ARGUMENT, "motion_create: channels or out");
  if (T < 1) return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_SIZE, "motion_create: T < 1");
  if (ldc < (size_t)sk->n_channels)
    return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_STRIDE, "motion_create: ldc < n_channels");
  if (!(frame_time > 0.0) || !tplvm__all_finite(&frame_time, 1))
    return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_FRAME_TIME, "motion_create: frame_time");
  for (t = 0; t < T; ++t)
    if (!tplvm__all_finite(ch + (size_t)t * ldc, (size_t)sk->n_channels))
      return TPLVM__FAILI(ctx, TPLVM_ERR_NOT_FINITE, "motion_create: channels of frame", t);
  if (!tplvm__size_ok((size_t)T, (size_t)sk->n_channels + 1, sizeof(double)))
    return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_SIZE, "motion_create: too large");
  b = (tplvm_motion *)tplvm__alloc(ctx, sizeof *b);
  if (!b) return TPLVM__FAIL(ctx, TPLVM_ERR_OUT_OF_MEMORY, "motion_create: object");
  *b = *sk;
  if (ctx)
    b->ctx = *ctx;
  else
    memset(&b->ctx, 0, sizeof b->ctx);
  b->n_frames = T;
  b->frame_time = frame_time;
  b->joints = (tplvm_joint *)tplvm__alloc(ctx, (size_t)sk->n_joints * sizeof(tplvm_joint));
  b->motion = (double *)tplvm__alloc(ctx, ((size_t)T * sk->n_channels + 1) * sizeof(double));
  if (!b->joints || !b->motion) {
    tplvm__free(ctx, b->joints);
    tplvm__free(ctx, b->motion);
    tplvm__free(ctx, b);
    return TPLVM__FAIL(ctx, TPLVM_ERR_OUT_OF_MEMORY, "motion_create: channels");
  }
  memcpy(b->joints, sk->joints, (size_t)sk->n_joints * sizeof(tplvm_joint));
  for (t = 0; t < T; ++t)
    memcpy(b->motion + (size_t)t * sk->n_channels, ch + (size_t)t * ldc,
           (size_t)sk->n_channels * sizeof(double));
  *out = b;
  return TPLVM_OK;
}

/* ============================================================================================
   >>impl-features
   ============================================================================================ */

struct tplvm_features {
  tplvm_context ctx;
  int n_joints, n_channels, dim, absolute, u;
  unsigned long long frames_fp; /* fingerprint of the joints' axis frames and orders */
  int pos_at[3];                /* data index of the root's x, y, z position channels */
  int rot_ax[3], rot_at[3];     /* the root's rotation channels in composition order */
  double root_axis[9], root_offset[3];
  int *parent;          /* n_joints, to recognise the skeleton */
  unsigned char *kind;  /* per channel: 0 dropped, 1 kept, 2 kept and unwrapped, 3 root */
  unsigned char *ctype; /* per channel: its tplvm_channel */
  int *fidx;            /* per channel: feature index of kinds 1 and 2 */
  double *drop_value;   /* per channel: training mean, for dropped channels */
  double *mean, *scale; /* dim */
};

#define TPLVM__FEAT_ROOT 7 /* d_fwd, d_side, height, d_heading, tilt x3 */

static double tplvm__wrap180(double a) { return a - 360.0 * ceil((a - 180.0) / 360.0); }

/* FNV-1a over each joint's axis frame and rotation order: skeletons whose channels mean
   different rotations must not share a mapping. */
static unsigned long long tplvm__frames_fp(const tplvm_motion *m) {
  unsigned long long h = 1469598103934665603ull;
  int j;
  size_t b;
  for (j = 0; j < m->n_joints; ++j) {
    const unsigned char *p = (const unsigned char *)m->joints[j].axis;
    for (b = 0; b < sizeof m->joints[j].axis; ++b) h = (h ^ p[b]) * 1099511628211ull;
    h = (h ^ (unsigned)m->joints[j].rot_reversed) * 1099511628211ull;
  }
  return h;
}

static tplvm_result tplvm__feat_match(const tplvm_features *f, const tplvm_motion *m) {
  int j, c;
  tplvm_result r = tplvm__skel_check(m);
  if (r < 0) return r;
  if (m->n_joints != f->n_joints || m->n_channels != f->n_channels ||
      tplvm__frames_fp(m) != f->frames_fp)
    return TPLVM_ERR_SKELETON_MISMATCH;
  for (j = 0; j < m->n_joints; ++j) {
    const tplvm_joint *jt = &m->joints[j];
    if (jt->parent != f->parent[j] || jt->first_channel < 0 || jt->n_channels < 0 ||
        jt->n_channels > 6 || jt->first_channel + jt->n_channels > m->n_channels)
      return TPLVM_ERR_SKELETON_MISMATCH;
    for (c = 0; c < jt->n_channels; ++c)
      if (f->ctype[jt->first_channel + c] != (unsigned char)jt->channel[c])
        return TPLVM_ERR_SKELETON_MISMATCH;
  }
  if (m->n_frames > 0 && !m->motion) return TPLVM_ERR_NULL_ARGUMENT;
  if (!tplvm__all_finite(m->motion, (size_t)m->n_frames * m->n_channels))
    return TPLVM_ERR_NOT_FINITE;
  return TPLVM_OK;
}

/* World rotation of the root at a frame, and its heading (degrees): the yaw of its forward
   axis (the axis after up) about up. */
static double tplvm__feat_heading(const tplvm_features *f, const tplvm_motion *m, const double *fr,
                                  double *rroot) {
  double t[3];
  int fw = (f->u + 1) % 3, sd = (f->u + 2) % 3;
  tplvm__joint_local(&m->joints[0], fr, rroot, t);
  return atan2(rroot[sd * 3 + fw], rroot[fw * 3 + fw]) / TPLVM__DEG;
}

/* Raw (unnormalised) features of every frame of m into y. */
static void tplvm__feat_raw(const tplvm_features *f, const tplvm_motion *m, double *y, size_t ldy) {
  int t, c, fw = (f->u + 1) % 3, sd = (f->u + 2) % 3;
  double hp = 0.0, pp[3] = {0, 0, 0};
  for (t = 0; t < m->n_frames; ++t) {
    const double *fr = m->motion + (size_t)t * m->n_channels;
    double *row = y + (size_t)t * ldy;
    if (!f->absolute) {
      double rr[9], ru[9], et[9], p[3], h;
      h = tplvm__feat_heading(f, m, fr, rr);
      tplvm__rot1(f->u, -h, ru);
      tplvm__m3mul(ru, rr, et);           /* R_tilt = R_up(-h) R_root */
      tplvm__m3mul(et, f->root_axis, et); /* E_tilt = C^T R_tilt C */
      tplvm__m3tmul(f->root_axis, et, et);
      tplvm__euler(et, f->rot_ax, t ? row - ldy + 4 : NULL, row + 4);
      for (c = 0; c < 3; ++c) p[c] = f->root_offset[c] + fr[f->pos_at[c]];
      if (t) {
        double df = p[fw] - pp[fw], ds = p[sd] - pp[sd], ch = cos(hp * TPLVM__DEG),
               sh = sin(hp * TPLVM__DEG);
        row[0] = ch * df + sh * ds;
        row[1] = -sh * df + ch * ds;
        row[3] = tplvm__wrap180(h - hp);
      }
      row[2] = p[f->u];
      hp = h;
      memcpy(pp, p, sizeof p);
    }
    for (c = 0; c < f->n_channels; ++c) {
      double v = fr[c];
      int k = f->fidx[c];
      if (f->kind[c] == 1)
        row[k] = v;
      else if (f->kind[c] == 2)
        row[k] = t ? v - 360.0 * floor((v - row[k - (ptrdiff_t)ldy]) / 360.0 + 0.5)
                   : tplvm__wrap180(v);
    }
  }
  if (!f->absolute && m->n_frames > 0) { /* the first frame repeats the second's differences */
    double *r0 = y;
    if (m->n_frames > 1) {
      r0[0] = y[ldy];
      r0[1] = y[ldy + 1];
      r0[3] = y[ldy + 3];
    } else
      r0[0] = r0[1] = r0[3] = 0.0;
  }
}

TPLVM_DEF void tplvm_features_destroy(tplvm_features *f) {
  tplvm_context ctx;
  if (!f) return;
  ctx = f->ctx;
  tplvm__free(&ctx, f);
}

/* The mapping's object with its arrays for tmp's sizes (n_joints, n_channels, dim); the
   scalars of tmp are copied, the arrays left for the caller. */
static tplvm_result tplvm__feat_alloc(const tplvm_context *ctx, const tplvm_features *tmp,
                                      tplvm_features **out) {
  size_t nc = (size_t)tmp->n_channels, nj = (size_t)tmp->n_joints, dim = (size_t)tmp->dim;
  size_t bytes = ((sizeof(tplvm_features) + 15) & ~(size_t)15) + (2 * dim + nc) * sizeof(double) +
                 (nc + nj) * sizeof(int) + 2 * nc + 16;
  unsigned char *mem = (unsigned char *)tplvm__alloc(ctx, bytes);
  tplvm_features *f = (tplvm_features *)mem;
  double *d;
  if (!mem) return TPLVM_ERR_OUT_OF_MEMORY;
  memset(mem, 0, bytes);
  *f = *tmp;
  if (ctx)
    f->ctx = *ctx;
  else
    memset(&f->ctx, 0, sizeof f->ctx);
  d = (double *)(mem + ((sizeof *f + 15) & ~(size_t)15)); /* doubles, ints, then bytes */
  f->mean = d;
  d += dim;
  f->scale = d;
  d += dim;
  f->drop_value = d;
  d += nc;
  f->fidx = (int *)d;
  f->parent = f->fidx + nc;
  f->kind = (unsigned char *)(f->parent + nj);
  f->ctype = f->kind + nc;
  *out = f;
  return TPLVM_OK;
}

TPLVM_DEF tplvm_result tplvm_features_create(const tplvm_context *ctx,
                                             const tplvm_features_desc *desc, int n_motions,
                                             const tplvm_motion *const *motions,
                                             tplvm_features **out) {
  static const int upax[3] = {1, 2, 0};
  tplvm_features tmp, *f;
  const tplvm_motion *m0;
  const tplvm_joint *root;
  tplvm_result r;
  int i, j, c, dim, npos = 0, nrot, maxf = 0;
  size_t nc, total = 0;
  double *buf, *s1, *s2, *cm;
  if (!desc || !motions || !out)
    return TPLVM__FAIL(ctx, TPLVM_ERR_NULL_ARGUMENT,
                       "features_create: desc or motions or out NULL");
  if (n_motions < 1) return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_SIZE, "features: n_motions");
  if ((int)desc->up < 0 || (int)desc->up >= TPLVM_UP_COUNT)
    return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_ENUM, "features: up");
  if (!tplvm__flag_ok(desc->absolute_root))
    return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_FLAG, "features: absolute_root");
  if (!tplvm__flag_ok(desc->no_normalise))
    return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_FLAG, "features: no_normalise");
  for (i = 0; i < n_motions; ++i)
    if (!motions[i])
      return TPLVM__FAIL(ctx, TPLVM_ERR_NULL_ARGUMENT, "features_create: motions[i] NULL");
  m0 = motions[0];
  if ((r = tplvm__skel_check(m0)) < 0) return TPLVM__FAIL(ctx, r, "features: skeleton");
  root = &m0->joints[0];
  if (root->parent != -1)
    return TPLVM__FAIL(ctx, TPLVM_ERR_SKELETON_MISMATCH, "features: joint 0 is not the root");
  memset(&tmp, 0, sizeof tmp);
  tmp.absolute = desc->absolute_root;
  tmp.u = upax[desc->up];
  tmp.n_joints = m0->n_joints;
  tmp.n_channels = m0->n_channels;
  tmp.frames_fp = tplvm__frames_fp(m0);
  if (!tmp.absolute) { /* the root needs x, y, z position and three distinct rotations */
    int seen[6] = {0, 0, 0, 0, 0, 0};
    for (c = 0; c < root->n_channels; ++c) {
      if (seen[root->channel[c]]++)
        return TPLVM__FAIL(ctx, TPLVM_ERR_ROOT_CHANNELS, "features: repeated root channel");
      if (root->channel[c] <= TPLVM_CH_ZPOS) {
        tmp.pos_at[root->channel[c]] = root->first_channel + c;
        npos++;
      }
    }
    nrot = tplvm__joint_rots(root, tmp.rot_ax, tmp.rot_at);
    if (npos != 3 || nrot != 3)
      return TPLVM__FAIL(ctx, TPLVM_ERR_ROOT_CHANNELS, "features: root channels");
    memcpy(tmp.root_axis, root->axis, sizeof tmp.root_axis);
    memcpy(tmp.root_offset, root->offset, sizeof tmp.root_offset);
  }
  nc = (size_t)m0->n_channels;
  dim = tmp.absolute ? 0 : TPLVM__FEAT_ROOT;
  for (c = 0; c < (int)nc; ++c)
    if (!(desc->drop && desc->drop[c]) ||
        (!tmp.absolute && c >= root->first_channel && c < root->first_channel + root->n_channels))
      dim++;
  if (!tmp.absolute && desc->drop)
    for (c = 0; c < root->n_channels; ++c)
      if (desc->drop[root->first_channel + c])
        return TPLVM__FAILI(
            ctx, TPLVM_ERR_INVALID_DROP,
            "features: the root's channel cannot be dropped:", root->first_channel + c);
  if (!tmp.absolute) dim -= root->n_channels;
  if (dim < 1) return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_DROP, "features: every channel dropped");
  tmp.dim = dim;
  if (tplvm__feat_alloc(ctx, &tmp, &f) < 0)
    return TPLVM__FAIL(ctx, TPLVM_ERR_OUT_OF_MEMORY, "features: object");
  for (j = 0; j < m0->n_joints; ++j) {
    const tplvm_joint *jt = &m0->joints[j];
    f->parent[j] = jt->parent;
    for (c = 0; c < jt->n_channels && jt->first_channel + c < (int)nc; ++c)
      f->ctype[jt->first_channel + c] = (unsigned char)jt->channel[c];
  }
  dim = f->absolute ? 0 : TPLVM__FEAT_ROOT;
  for (c = 0; c < (int)nc; ++c) {
    f->fidx[c] = -1;
    if (!f->absolute && c >= root->first_channel && c < root->first_channel + root->n_channels)
      f->kind[c] = 3;
    else if (desc->drop && desc->drop[c])
      f->kind[c] = 0;
    else {
      f->kind[c] = f->ctype[c] >= TPLVM_CH_XROT ? 2 : 1;
      f->fidx[c] = dim++;
    }
  }
  r = TPLVM_OK;
  for (i = 0; i < n_motions && r == TPLVM_OK; ++i) {
    r = tplvm__feat_match(f, motions[i]);
    if (motions[i]->n_frames > maxf) maxf = motions[i]->n_frames;
    total += (size_t)(motions[i]->n_frames > 0 ? motions[i]->n_frames : 0);
  }
  if (r < 0) {
    tplvm__free(ctx, f);
    return TPLVM__FAILI(ctx, r, "features_create: motion", i - 1);
  }
  if (total < 1) {
    tplvm__free(ctx, f);
    return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_SIZE, "features_create: no frames in the motions");
  }
  buf = (double *)tplvm__alloc(ctx, ((size_t)maxf * f->dim + 2u * f->dim + nc) * sizeof(double));
  if (!buf) {
    tplvm__free(ctx, f);
    return TPLVM__FAIL(ctx, TPLVM_ERR_OUT_OF_MEMORY, "features: scratch");
  }
  s1 = buf + (size_t)maxf * f->dim;
  s2 = s1 + f->dim;
  cm = s2 + f->dim;
  memset(s1, 0, (2u * f->dim + nc) * sizeof(double));
  for (i = 0; i < n_motions; ++i) { /* means first, then centred squares: no cancellation */
    const tplvm_motion *m = motions[i];
    size_t t;
    tplvm__feat_raw(f, m, buf, (size_t)f->dim);
    for (t = 0; t < (size_t)m->n_frames; ++t) {
      for (c = 0; c < f->dim; ++c) s1[c] += buf[t * f->dim + c];
      for (c = 0; c < (int)nc; ++c) cm[c] += m->motion[t * nc + c];
    }
  }
  for (c = 0; c < f->dim; ++c) f->mean[c] = s1[c] / (double)total;
  for (c = 0; c < (int)nc; ++c) f->drop_value[c] = cm[c] / (double)total;
  for (i = 0; i < n_motions; ++i) {
    const tplvm_motion *m = motions[i];
    size_t t;
    tplvm__feat_raw(f, m, buf, (size_t)f->dim);
    for (t = 0; t < (size_t)m->n_frames; ++t)
      for (c = 0; c < f->dim; ++c) {
        double d = buf[t * f->dim + c] - f->mean[c];
        s2[c] += d * d;
      }
  }
  for (c = 0; c < f->dim; ++c) {
    double sd = sqrt(s2[c] / (double)total);
    f->scale[c] = sd > 1e-9 * (1.0 + fabs(f->mean[c])) ? sd : 1.0;
    if (desc->no_normalise) {
      f->mean[c] = 0.0;
      f->scale[c] = 1.0;
    }
  }
  tplvm__free(ctx, buf);
  *out = f;
  return TPLVM_OK;
}

TPLVM_DEF int tplvm_features_dim(const tplvm_features *f) { return f ? f->dim : 0; }

TPLVM_DEF tplvm_result tplvm_features_normalisation(const tplvm_features *f, tplvm_real *mean,
                                                    tplvm_real *scale) {
  if (!f || !mean || !scale)
    return TPLVM__FAIL(TPLVM__CTX(f), TPLVM_ERR_NULL_ARGUMENT,
                       "features_normalisation: f or mean or scale NULL");
  memcpy(mean, f->mean, (size_t)f->dim * sizeof(double));
  memcpy(scale, f->scale, (size_t)f->dim * sizeof(double));
  return TPLVM_OK;
}

TPLVM_DEF tplvm_result tplvm_features_encode(const tplvm_features *f, const tplvm_motion *m,
                                             tplvm_real *y, size_t ldy) {
  tplvm_result r;
  int t, c;
  if (!f || !m || !y)
    return TPLVM__FAIL(TPLVM__CTX(f), TPLVM_ERR_NULL_ARGUMENT, "features_encode: f or m or y NULL");
  if (ldy < (size_t)f->dim)
    return TPLVM__FAIL(TPLVM__CTX(f), TPLVM_ERR_INVALID_STRIDE, "features_encode: ldy < dim");
  if ((r = tplvm__feat_match(f, m)) < 0) return TPLVM__FAIL(TPLVM__CTX(f), r, "features_encode: m");
  if (m->n_frames < 1)
    return TPLVM__FAIL(TPLVM__CTX(f), TPLVM_ERR_INVALID_SIZE, "features_encode: n_frames < 1");
  tplvm__feat_raw(f, m, y, ldy);
  for (t = 0; t < m->n_frames; ++t)
    for (c = 0; c < f->dim; ++c)
      y[(size_t)t * ldy + c] = (y[(size_t)t * ldy + c] - f->mean[c]) / f->scale[c];
  return TPLVM_OK;
}

TPLVM_DEF tplvm_result tplvm_features_root_state(const tplvm_features *f, const tplvm_motion *m,
                                                 int frame, tplvm_root_state *s) {
  tplvm_result r;
  const double *fr;
  double rr[9];
  int c;
  if (!f || !m || !s)
    return TPLVM__FAIL(TPLVM__CTX(f), TPLVM_ERR_NULL_ARGUMENT,
                       "features_root_state: f or m or s NULL");
  if ((r = tplvm__feat_match(f, m)) < 0)
    return TPLVM__FAIL(TPLVM__CTX(f), r, "features_root_state: m");
  if (f->absolute)
    return TPLVM__FAIL(TPLVM__CTX(f), TPLVM_ERR_ROOT_CHANNELS, "features_root_state: absolute");
  if (frame < 0 || frame >= m->n_frames)
    return TPLVM__FAIL(TPLVM__CTX(f), TPLVM_ERR_INVALID_SIZE, "features_root_state: frame");
  fr = m->motion + (size_t)frame * m->n_channels;
  for (c = 0; c < 3; ++c) s->position[c] = f->root_offset[c] + fr[f->pos_at[c]];
  s->heading = tplvm__feat_heading(f, m, fr, rr);
  return TPLVM_OK;
}

/* The root's world position p (3) and heading h along a decode: frame 0 from the start,
   later frames from the previous one and this frame's raw differences. */
static void tplvm__feat_root_step(const tplvm_features *f, int t, const double *raw,
                                  const tplvm_root_state *start, double *p, double *h) {
  int fw = (f->u + 1) % 3, sd = (f->u + 2) % 3;
  if (t == 0) {
    p[0] = start ? start->position[0] : 0.0;
    p[1] = start ? start->position[1] : 0.0;
    p[2] = start ? start->position[2] : 0.0;
    *h = start ? start->heading : 0.0;
  } else {
    double ch = cos(*h * TPLVM__DEG), sh = sin(*h * TPLVM__DEG), pf = p[fw], ps = p[sd];
    p[fw] = pf + ch * raw[0] - sh * raw[1];
    p[sd] = ps + sh * raw[0] + ch * raw[1];
    *h += raw[3];
  }
  p[f->u] = raw[2];
}

/* ---- saving and loading the mapping and skeletons ---- */

static tplvm_result tplvm__feat_copy(const tplvm_context *ctx, const tplvm_features *s,
                                     tplvm_features **out) {
  tplvm_features *f;
  size_t nc = (size_t)s->n_channels;
  tplvm_result r = tplvm__feat_alloc(ctx, s, &f);
  if (r < 0) return r;
  memcpy(f->mean, s->mean, (size_t)s->dim * sizeof(double));
  memcpy(f->scale, s->scale, (size_t)s->dim * sizeof(double));
  memcpy(f->drop_value, s->drop_value, nc * sizeof(double));
  memcpy(f->fidx, s->fidx, nc * sizeof(int));
  memcpy(f->parent, s->parent, (size_t)s->n_joints * sizeof(int));
  memcpy(f->kind, s->kind, nc);
  memcpy(f->ctype, s->ctype, nc);
  *out = f;
  return TPLVM_OK;
}

/* The mapping's layout: sizes and root description, then the arrays. */
static void tplvm__feat_io(tplvm__io *io, tplvm_features *f) {
  int c;
  tplvm__io_int(io, &f->n_joints, 1, TPLVM_MAX_JOINTS);
  tplvm__io_int(io, &f->n_channels, 0, 6 * TPLVM_MAX_JOINTS);
  tplvm__io_int(io, &f->dim, 1, 6 * TPLVM_MAX_JOINTS + TPLVM__FEAT_ROOT);
  tplvm__io_int(io, &f->absolute, 0, 1);
  tplvm__io_int(io, &f->u, 0, 2);
  tplvm__io_u64(io, &f->frames_fp);
  if (io->err != TPLVM_OK) return;
  for (c = 0; c < 3; ++c) {
    tplvm__io_int(io, &f->pos_at[c], 0, f->n_channels > 0 ? f->n_channels - 1 : 0);
    tplvm__io_int(io, &f->rot_ax[c], 0, 2);
    tplvm__io_int(io, &f->rot_at[c], 0, f->n_channels > 0 ? f->n_channels - 1 : 0);
  }
  tplvm__io_f64s(io, f->root_axis, 9, 1);
  tplvm__io_f64s(io, f->root_offset, 3, 1);
  tplvm__io_ints(io, f->parent, (size_t)f->n_joints, -1, f->n_joints - 1);
  tplvm__io_small(io, f->kind, (size_t)f->n_channels, 3);
  tplvm__io_small(io, f->ctype, (size_t)f->n_channels, (unsigned)TPLVM_CH_COUNT - 1);
  tplvm__io_ints(io, f->fidx, (size_t)f->n_channels, -1, f->dim - 1);
  tplvm__io_f64s(io, f->drop_value, (size_t)f->n_channels, 1);
  tplvm__io_f64s(io, f->mean, (size_t)f->dim, 1);
  tplvm__io_f64s(io, f->scale, (size_t)f->dim, 1);
}

/* What decoding relies on, beyond the layout's ranges: a tree of joints, kept channels that
   point at features after the root's, root channels only with a heading-invariant root, three
   distinct root rotation axes, positive scales. */
static tplvm_result tplvm__feat_check(const tplvm_features *f) {
  int c, j, first = f->absolute ? 0 : TPLVM__FEAT_ROOT;
  if (f->parent[0] != -1) return TPLVM_ERR_CORRUPT;
  for (j = 1; j < f->n_joints; ++j)
    if (f->parent[j] < 0 || f->parent[j] >= j) return TPLVM_ERR_CORRUPT;
  if (f->n_channels < 1 && !f->absolute) return TPLVM_ERR_CORRUPT;
  for (c = 0; c < f->n_channels; ++c) {
    if ((f->kind[c] == 1 || f->kind[c] == 2) && (f->fidx[c] < first || f->fidx[c] >= f->dim))
      return TPLVM_ERR_CORRUPT;
    if (f->kind[c] == 3 && f->absolute) return TPLVM_ERR_CORRUPT;
  }
  if (!f->absolute) { /* kind 3 on exactly the root's six channels, which decoding writes */
    int k, n3 = 0;
    for (c = 0; c < f->n_channels; ++c) {
      int root = 0;
      for (k = 0; k < 3; ++k) root |= c == f->pos_at[k] || c == f->rot_at[k];
      if ((f->kind[c] == 3) != root) return TPLVM_ERR_CORRUPT;
      n3 += root;
    }
    if (n3 != 6) return TPLVM_ERR_CORRUPT;
  }
  if (!f->absolute && (f->dim < TPLVM__FEAT_ROOT || f->rot_ax[0] == f->rot_ax[1] ||
                       f->rot_ax[1] == f->rot_ax[2] || f->rot_ax[0] == f->rot_ax[2]))
    return TPLVM_ERR_CORRUPT;
  for (c = 0; c < f->dim; ++c)
    if (!(f->scale[c] > 0.0)) return TPLVM_ERR_CORRUPT;
  return TPLVM_OK;
}

/* A skeleton's layout: sizes, frame time and units, then each joint. */
static void tplvm__skel_io(tplvm__io *io, tplvm_motion *m) {
  int j, c, nch;
  tplvm_joint tmp;
  tplvm__io_int(io, &m->n_joints, 1, TPLVM_MAX_JOINTS);
  tplvm__io_int(io, &m->n_channels, 0, 6 * TPLVM_MAX_JOINTS);
  tplvm__io_real(io, &m->frame_time, 0.0, 3600.0);
  tplvm__io_real(io, &m->length_unit, 0.0, DBL_MAX);
  tplvm__io_real(io, &m->metres_per_unit, 0.0, DBL_MAX);
  for (j = 0; j < m->n_joints && io->err == TPLVM_OK; ++j) {
    tplvm_joint *jt = m->joints ? &m->joints[j] : &tmp;
    if (io->reading) memset(jt, 0, sizeof *jt);
    tplvm__io_str(io, jt->name, TPLVM_JOINT_NAME);
    tplvm__io_int(io, &jt->parent, -1, j - 1);
    tplvm__io_f64s(io, jt->offset, 3, 1);
    tplvm__io_int(io, &jt->n_channels, 0, 6);
    nch = io->err == TPLVM_OK ? jt->n_channels : 0;
    for (c = 0; c < nch; ++c) {
      int t = (int)jt->channel[c];
      tplvm__io_int(io, &t, 0, (int)TPLVM_CH_COUNT - 1);
      jt->channel[c] = (tplvm_channel)t;
    }
    tplvm__io_int(io, &jt->first_channel, 0, 6 * TPLVM_MAX_JOINTS);
    tplvm__io_int(io, &jt->rot_reversed, 0, 1);
    tplvm__io_f64s(io, jt->axis, 9, 1);
    tplvm__io_f64s(io, &jt->limits[0][0], 12, 0); /* ASF limits may be infinite */
    tplvm__io_int(io, &jt->has_end, 0, 1);
    tplvm__io_f64s(io, jt->end_offset, 3, 1);
  }
}

/* A skeleton object (no frames) for tmp's joint count; the joints are left for the caller. */
static tplvm_result tplvm__skel_alloc(const tplvm_context *ctx, const tplvm_motion *tmp,
                                      tplvm_motion **out) {
  tplvm_motion *m = (tplvm_motion *)tplvm__alloc(ctx, sizeof *m);
  if (!m) return TPLVM_ERR_OUT_OF_MEMORY;
  memset(m, 0, sizeof *m);
  if (ctx) m->ctx = *ctx;
  m->n_joints = tmp->n_joints;
  m->n_channels = tmp->n_channels;
  m->frame_time = tmp->frame_time;
  m->length_unit = tmp->length_unit;
  m->metres_per_unit = tmp->metres_per_unit;
  m->joints = (tplvm_joint *)tplvm__alloc(ctx, (size_t)tmp->n_joints * sizeof(tplvm_joint));
  m->motion = (double *)tplvm__alloc(ctx, sizeof(double));
  if (!m->joints || !m->motion) {
    tplvm_motion_destroy(m);
    return TPLVM_ERR_OUT_OF_MEMORY;
  }
  memset(m->joints, 0, (size_t)tmp->n_joints * sizeof(tplvm_joint));
  m->motion[0] = 0.0;
  *out = m;
  return TPLVM_OK;
}

static tplvm_result tplvm__skel_copy(const tplvm_context *ctx, const tplvm_motion *s,
                                     tplvm_motion **out) {
  tplvm_result r = tplvm__skel_alloc(ctx, s, out);
  if (r < 0) return r;
  memcpy((*out)->joints, s->joints, (size_t)s->n_joints * sizeof(tplvm_joint));
  return TPLVM_OK;
}

/* Features file: "TPLVMFT\0", u32 version (1), FEAT, optional SKEL, checksum. */
#define TPLVM__FT_VERSION 1u
static const unsigned char tplvm__ft_magic[8] = {'T', 'P', 'L', 'V', 'M', 'F', 'T', 0};

static void tplvm__feat_body(tplvm__io *io, void *obj) {
  tplvm__feat_io(io, (tplvm_features *)obj);
}

static void tplvm__feat_write(tplvm__io *io, const void *obj) {
  tplvm__io_put_head(io, tplvm__ft_magic, TPLVM__FT_VERSION);
  tplvm__io_put_section(io, TPLVM__TAG('F', 'E', 'A', 'T'), tplvm__feat_body,
                        (void *)(uintptr_t)obj);
  tplvm__io_put_checksum(io);
}

TPLVM_DEF tplvm_result tplvm_features_save(const tplvm_features *f, void *buf, size_t cap,
                                           size_t *size) {
  if (!f || !size)
    return TPLVM__FAIL(TPLVM__CTX(f), TPLVM_ERR_NULL_ARGUMENT, "features_save: f or size NULL");
  {
    tplvm_result r = tplvm__io_save(tplvm__feat_write, f, buf, cap, size);
    return r < 0 ? TPLVM__FAIL(&f->ctx, r, "features_save: cap") : r;
  }
}

TPLVM_DEF tplvm_result tplvm_features_load(const tplvm_context *ctx, const void *buf, size_t size,
                                           tplvm_features **out) {
  tplvm__io io, sec;
  tplvm_features dry, *f = NULL;
  unsigned ver = 0, tag = 0;
  tplvm_result r;
  if (!buf || !out)
    return TPLVM__FAIL(ctx, TPLVM_ERR_NULL_ARGUMENT, "features_load: buf or out NULL");
  if ((r = tplvm__io_open(&io, buf, size, tplvm__ft_magic, TPLVM__FT_VERSION, 1, &ver)) < 0)
    return TPLVM__FAIL(ctx, r, "features: header");
  if (!tplvm__io_get_section(&io, &tag, &sec)) return TPLVM__FAIL(ctx, io.err, "features: section");
  if (tag != TPLVM__TAG('F', 'E', 'A', 'T') || io.at != io.size)
    return TPLVM__FAIL(ctx, TPLVM_ERR_CORRUPT, "features: sections");
  memset(&dry, 0, sizeof dry);
  if ((r = tplvm__io_run(&sec, tplvm__feat_body, &dry)) < 0)
    return TPLVM__FAIL(ctx, r, "features: layout");
  if ((r = tplvm__feat_alloc(ctx, &dry, &f)) < 0) return TPLVM__FAIL(ctx, r, "features: object");
  r = tplvm__io_run(&sec, tplvm__feat_body, f);
  if (r == TPLVM_OK) r = tplvm__feat_check(f);
  if (r < 0) {
    tplvm_features_destroy(f);
    return TPLVM__FAIL(ctx, r, "features: values");
  }
  *out = f;
  return TPLVM_OK;
}

#ifndef TPLVM_NO_STDIO
TPLVM_DEF tplvm_result tplvm_features_save_file(const tplvm_features *f, const char *path) {
  if (!f || !path)
    return TPLVM__FAIL(TPLVM__CTX(f), TPLVM_ERR_NULL_ARGUMENT,
                       "features_save_file: f or path NULL");
  return tplvm__io_save_file(&f->ctx, tplvm__feat_write, f, path, "features_save_file: path");
}

static tplvm_result tplvm__features_load_any(const tplvm_context *ctx, const void *buf, size_t len,
                                             void *out) {
  return tplvm_features_load(ctx, buf, len, (tplvm_features **)out);
}

TPLVM_DEF tplvm_result tplvm_features_load_file(const tplvm_context *ctx, const char *path,
                                                tplvm_features **out) {
  if (!path || !out)
    return TPLVM__FAIL(ctx, TPLVM_ERR_NULL_ARGUMENT, "features_load_file: path or out NULL");
  return tplvm__io_load_file(ctx, path, tplvm__features_load_any, out, "features: read file");
}
#endif

/* One frame of a decode: channels out from features y. With follow 0 the root is placed at
   *root; else it moves from *root by the frame's differences and its Euler angles are chosen
   nearest those in prev (the previous frame's channels, which may be out itself). *root gets
   the frame's root. */
static void tplvm__feat_decode_frame(const tplvm_features *f, int follow, const double *yr,
                                     tplvm_root_state *root, double *out, const double *prev) {
  int c, k;
  double ref[3] = {0, 0, 0};
  if (!f->absolute && follow)
    for (c = 0; c < 3; ++c) ref[c] = prev[f->rot_at[c]]; /* before out is written */
  for (c = 0; c < f->n_channels; ++c) {
    k = f->fidx[c];
    if (f->kind[c] == 0)
      out[c] = f->drop_value[c];
    else if (f->kind[c] != 3)
      out[c] = yr[k] * f->scale[k] + f->mean[k];
  }
  if (!f->absolute) {
    double raw[TPLVM__FEAT_ROOT], et[9], ru[9], e[3], p[3], h;
    for (k = 0; k < TPLVM__FEAT_ROOT; ++k) raw[k] = yr[k] * f->scale[k] + f->mean[k];
    memcpy(p, root->position, sizeof p);
    h = root->heading;
    tplvm__feat_root_step(f, follow, raw, root, p, &h);
    for (c = 0; c < 3; ++c) out[f->pos_at[c]] = p[c] - f->root_offset[c];
    /* E_root = C^T R_up(h) C E_tilt */
    tplvm__rot1(f->rot_ax[0], raw[4], et);
    tplvm__rot1(f->rot_ax[1], raw[5], ru);
    tplvm__m3mul(et, ru, et);
    tplvm__rot1(f->rot_ax[2], raw[6], ru);
    tplvm__m3mul(et, ru, et);
    tplvm__m3mul(f->root_axis, et, et);
    tplvm__rot1(f->u, h, ru);
    tplvm__m3mul(ru, et, et);
    tplvm__m3tmul(f->root_axis, et, et);
    tplvm__euler(et, f->rot_ax, follow ? ref : NULL, e);
    for (c = 0; c < 3; ++c) out[f->rot_at[c]] = e[c];
    memcpy(root->position, p, sizeof p);
    root->heading = h;
  }
}

TPLVM_DEF tplvm_result tplvm_features_decode(const tplvm_features *f, int T, const tplvm_real *y,
                                             size_t ldy, const tplvm_root_state *start,
                                             tplvm_real *ch, size_t ldc) {
  int t, c;
  tplvm_root_state rs;
  if (!f || !y || !ch)
    return TPLVM__FAIL(TPLVM__CTX(f), TPLVM_ERR_NULL_ARGUMENT,
                       "features_decode: f or y or ch NULL");
  if (T < 1) return TPLVM__FAIL(TPLVM__CTX(f), TPLVM_ERR_INVALID_SIZE, "features_decode: T < 1");
  if (ldy < (size_t)f->dim || ldc < (size_t)f->n_channels)
    return TPLVM__FAIL(TPLVM__CTX(f), TPLVM_ERR_INVALID_STRIDE,
                       "features_decode: ldy < dim or ldc < n_channels");
  if ((start && (!tplvm__all_finite(start->position, 3) || !tplvm__all_finite(&start->heading, 1))))
    return TPLVM__FAIL(TPLVM__CTX(f), TPLVM_ERR_NOT_FINITE, "features_decode");
  for (t = 0; t < T; ++t)
    for (c = 0; c < f->dim; ++c)
      if (!tplvm__all_finite(y + (size_t)t * ldy + c, 1))
        return TPLVM__FAIL(TPLVM__CTX(f), TPLVM_ERR_NOT_FINITE,
                           "features_decode: y + t * ldy + c not finite");
  memset(&rs, 0, sizeof rs);
  if (start) rs = *start;
  for (t = 0; t < T; ++t)
    tplvm__feat_decode_frame(f, t > 0, y + (size_t)t * ldy, &rs, ch + (size_t)t * ldc,
                             t ? ch + (size_t)(t - 1) * ldc : NULL);
  return TPLVM_OK;
}

/* ============================================================================================
   >>impl-animate
   ============================================================================================ */

typedef struct tplvm__anim {
  tplvm__inf in; /* the pose and dynamics terms */
  const tplvm_features *f;
  const tplvm_motion *sk;
  const tplvm_constraint *k;
  const int *order; /* constraints by frame */
  int T, D, Q, nk;
  double inv_s2s, mu;
  double *var;      /* D: training variance of each normalised feature */
  double *z;        /* T x D: the frames in the model's normalised units */
  double *ph, *gph; /* T x 4: root position and heading of each frame, their gradients */
  double *q, *gq, *pos, *rot, *jac; /* local channels of a frame, FK, Jacobian rows (3 x nc) */
  double *lam, *res;                /* nk x 3 multipliers and residuals */
  double *gtmp;                     /* a gradient's worth of scratch */
  double lp, ld, ls;                /* the terms at the last evaluation */
  int evals;
  tplvm_progress_fn progress; /* the caller's, and its user pointer */
  void *puser;
} tplvm__anim;

static int tplvm__anim_progress(void *user, const tplvm_lbfgs_progress *p) {
  const tplvm__anim *A = (const tplvm__anim *)user;
  return A->progress ? A->progress(A->puser, p) : 0;
}

/* Channels of frame t in the root's local frame (horizontal position 0, heading 0): the root
   turned by its tilt only, at its height. */
static void tplvm__anim_local(const tplvm_features *f, const double *yt, double *q) {
  int c, fw = (f->u + 1) % 3, sd = (f->u + 2) % 3;
  for (c = 0; c < f->n_channels; ++c) {
    int k = f->fidx[c];
    if (f->kind[c] == 0)
      q[c] = f->drop_value[c];
    else if (f->kind[c] != 3)
      q[c] = yt[k] * f->scale[k] + f->mean[k];
  }
  q[f->pos_at[f->u]] = yt[2] * f->scale[2] + f->mean[2] - f->root_offset[f->u];
  q[f->pos_at[fw]] = -f->root_offset[fw];
  q[f->pos_at[sd]] = -f->root_offset[sd];
  for (c = 0; c < 3; ++c) q[f->rot_at[c]] = yt[4 + c] * f->scale[4 + c] + f->mean[4 + c];
}

/* The constrained point of constraint c in the local frame (pos, rot of its frame). */
static void tplvm__anim_point(const tplvm__anim *A, const tplvm_constraint *c, double *p) {
  if (c->end_site)
    tplvm__fk_end_run(A->sk, A->pos, A->rot, c->joint, p);
  else
    memcpy(p, A->pos + 3 * c->joint, 3 * sizeof(double));
}

/* World position p of a local point pl at frame t: P_t + R_up(h_t) pl. */
static void tplvm__anim_world(const tplvm__anim *A, int t, const double *pl, double *p) {
  double ru[9];
  int c;
  tplvm__rot1(A->f->u, A->ph[4 * t + 3], ru);
  tplvm__m3vec(ru, pl, p);
  for (c = 0; c < 3; ++c)
    if (c != A->f->u) p[c] += A->ph[4 * t + c];
}

/* Root path of the sequence (A->ph) from the start s (P_fw, P_sd, heading). */
static void tplvm__anim_path(tplvm__anim *A, const double *y, const double *s) {
  const tplvm_features *f = A->f;
  tplvm_root_state st;
  double p[3], h = 0.0, raw[TPLVM__FEAT_ROOT];
  int t, k, fw = (f->u + 1) % 3, sd = (f->u + 2) % 3;
  memset(&st, 0, sizeof st);
  st.position[fw] = s[0];
  st.position[sd] = s[1];
  st.heading = s[2];
  for (t = 0; t < A->T; ++t) {
    const double *yt = y + (size_t)t * A->D;
    for (k = 0; k < TPLVM__FEAT_ROOT; ++k) raw[k] = yt[k] * f->scale[k] + f->mean[k];
    tplvm__feat_root_step(f, t, raw, &st, p, &h);
    memcpy(A->ph + 4 * t, p, sizeof p);
    A->ph[4 * t + 3] = h;
  }
}

/* The constraint terms: residuals into A->res, sum lambda.r + mu/2 |r|^2 returned; with g,
   its gradient added (y block at g, start at gs). */
static double tplvm__anim_constraints(tplvm__anim *A, const double *y, const double *s, double *g,
                                      double *gs) {
  const tplvm_features *f = A->f;
  const tplvm_motion *sk = A->sk;
  int i, c, t = -1, nc = sk->n_channels, fw = (f->u + 1) % 3, sd = (f->u + 2) % 3;
  double val = 0.0;
  tplvm__anim_path(A, y, s);
  if (g) memset(A->gph, 0, (size_t)A->T * 4 * sizeof(double));
  for (i = 0; i < A->nk; ++i) {
    const tplvm_constraint *ck = &A->k[A->order[i]];
    double pl[3], pw[3], gw[3], gl[3], ru[9], *r = A->res + 3 * A->order[i],
                                              *lam = A->lam + 3 * A->order[i];
    int a;
    if (ck->frame != t) {
      t = ck->frame;
      tplvm__anim_local(f, y + (size_t)t * A->D, A->q);
      tplvm__fk_run(sk, A->q, A->pos, A->rot);
    }
    tplvm__anim_point(A, ck, pl);
    tplvm__anim_world(A, t, pl, pw);
    for (c = 0; c < 3; ++c) {
      r[c] = pw[c] - ck->target[c];
      val += lam[c] * r[c] + 0.5 * A->mu * r[c] * r[c];
      gw[c] = lam[c] + A->mu * r[c];
    }
    if (!g) continue;
    A->gph[4 * t + fw] += gw[fw];
    A->gph[4 * t + sd] += gw[sd];
    { /* d/dh R_up(h) pl = e_up x (R_up pl), per degree */
      double e[3] = {0, 0, 0}, d[3], v[3];
      for (c = 0; c < 3; ++c) v[c] = pw[c] - (c == f->u ? 0.0 : A->ph[4 * t + c]);
      e[f->u] = 1.0;
      d[0] = e[1] * v[2] - e[2] * v[1];
      d[1] = e[2] * v[0] - e[0] * v[2];
      d[2] = e[0] * v[1] - e[1] * v[0];
      A->gph[4 * t + 3] += (gw[0] * d[0] + gw[1] * d[1] + gw[2] * d[2]) * TPLVM__DEG;
    }
    tplvm__rot1(f->u, A->ph[4 * t + 3], ru);
    for (c = 0; c < 3; ++c) gl[c] = ru[c] * gw[0] + ru[3 + c] * gw[1] + ru[6 + c] * gw[2];
    memset(A->jac, 0, 3u * nc * sizeof(double));
    for (a = ck->joint; a >= 0; a = sk->joints[a].parent)
      tplvm__fk_jac_joint(sk, A->q, A->pos, A->rot, a, pl, A->jac, A->jac + nc, A->jac + 2 * nc);
    for (c = 0; c < nc; ++c)
      A->gq[c] = gl[0] * A->jac[c] + gl[1] * A->jac[nc + c] + gl[2] * A->jac[2 * nc + c];
    { /* channels back to the frame's features */
      double *gt = g + (size_t)t * A->D;
      for (c = 0; c < nc; ++c)
        if (f->kind[c] == 1 || f->kind[c] == 2) gt[f->fidx[c]] += A->gq[c] * f->scale[f->fidx[c]];
      gt[2] += A->gq[f->pos_at[f->u]] * f->scale[2];
      for (c = 0; c < 3; ++c) gt[4 + c] += A->gq[f->rot_at[c]] * f->scale[4 + c];
    }
  }
  if (!g) return val;
  for (t = A->T - 1; t >= 1; --t) { /* back along the root path */
    double *gt = g + (size_t)t * A->D, hp = A->ph[4 * (t - 1) + 3], ch = cos(hp * TPLVM__DEG),
           sh = sin(hp * TPLVM__DEG), gf = A->gph[4 * t + fw], gsd = A->gph[4 * t + sd],
           r0 = y[(size_t)t * A->D] * f->scale[0] + f->mean[0],
           r1 = y[(size_t)t * A->D + 1] * f->scale[1] + f->mean[1];
    gt[0] += (gf * ch + gsd * sh) * f->scale[0];
    gt[1] += (-gf * sh + gsd * ch) * f->scale[1];
    gt[3] += A->gph[4 * t + 3] * f->scale[3];
    A->gph[4 * (t - 1) + 3] += A->gph[4 * t + 3] +
                               (gf * (-sh * r0 - ch * r1) + gsd * (ch * r0 - sh * r1)) * TPLVM__DEG;
    A->gph[4 * (t - 1) + fw] += gf;
    A->gph[4 * (t - 1) + sd] += gsd;
  }
  gs[0] += A->gph[fw];
  gs[1] += A->gph[sd];
  gs[2] += A->gph[3];
  return val;
}

/* The whole objective at v = [Y (T x D), X (T x Q), start (3)] (gradient into A->gtmp when
   the optimiser asks for none: the terms compute it on the way). */
static tplvm_real tplvm__anim_eval(void *user, const tplvm_real *v, tplvm_real *g, int nv) {
  tplvm__anim *A = (tplvm__anim *)user;
  const tplvm_gplvm *m = A->in.m;
  const double *y = v, *xs = v + (size_t)A->T * A->D, *s = xs + (size_t)A->T * A->Q;
  double *gy = g ? g : A->gtmp, *gx = gy + (size_t)A->T * A->D, *gs = gx + (size_t)A->T * A->Q;
  double lp, ld, ls = 0.0, lc;
  int t, c;
  memset(gy, 0, (size_t)nv * sizeof(double));
  for (t = 0; t < A->T; ++t)
    for (c = 0; c < A->D; ++c) {
      size_t i = (size_t)t * A->D + c;
      A->z[i] = (y[i] - m->mean[c]) / m->scale[c];
    }
  lp = tplvm__pose_nll(&A->in, xs, A->T, A->z, gx); /* L_pose */
  for (t = 0; t < A->T; ++t)
    for (c = 0; c < A->D; ++c)
      gy[(size_t)t * A->D + c] += A->in.bgz[(size_t)t * A->D + c] / m->scale[c];
  ld = tplvm__dyn_nll(&A->in, xs, A->T, gx); /* L_dyn */
  for (t = 0; t + 1 < A->T; ++t)             /* L_smooth */
    for (c = 0; c < A->D; ++c) {
      double dz = (y[(size_t)(t + 1) * A->D + c] - y[(size_t)t * A->D + c]) / m->scale[c],
             w = A->inv_s2s / A->var[c];
      ls += w * dz * dz;
      gy[(size_t)(t + 1) * A->D + c] += 2.0 * w * dz / m->scale[c];
      gy[(size_t)t * A->D + c] -= 2.0 * w * dz / m->scale[c];
    }
  lc = tplvm__anim_constraints(A, y, s, gy, gs);
  A->lp = lp;
  A->ld = ld;
  A->ls = ls;
  A->evals++;
  return lp + ld + ls + lc;
}

/* The description checked, each failure logged (to the model's context) naming its field or
   the constraint's index; what names the caller. */
static tplvm_result tplvm__anim_check(const tplvm_animate_desc *d, const char *what) {
  const tplvm_context *ctx = d && d->model ? &d->model->ctx : NULL;
  const tplvm_gplvm *m;
  const tplvm_features *f;
  int i;
  tplvm_result r;
  if (!d || !d->model || !d->features || !d->skeleton || !d->constraints)
    return TPLVM__FAIL(ctx, TPLVM_ERR_NULL_ARGUMENT, what); /* desc, model, features, ... */
  m = d->model;
  f = d->features;
  if (!m->n_act) return TPLVM__FAIL(ctx, TPLVM_ERR_NO_DYNAMICS, "animate: model without dynamics");
  if (d->activity < 0 || d->activity >= m->n_act)
    return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_ACTIVITY, "animate: activity");
  if (d->T < 2 || d->n_constraints < 1 || d->T > (1 << 24))
    return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_SIZE, "animate: T or n_constraints");
  if (f->absolute)
    return TPLVM__FAIL(ctx, TPLVM_ERR_ROOT_CHANNELS, "animate: absolute-root features");
  if (f->dim != m->d)
    return TPLVM__FAIL(ctx, TPLVM_ERR_SKELETON_MISMATCH, "animate: features of another dimension");
  if ((r = tplvm__skel_check(d->skeleton)) < 0) return TPLVM__FAIL(ctx, r, "animate: skeleton");
  { /* the skeleton's layout must be the features' (its frames, if any, are not used) */
    tplvm_motion sk = *d->skeleton;
    sk.n_frames = 0;
    if ((r = tplvm__feat_match(f, &sk)) < 0)
      return TPLVM__FAIL(ctx, r, "animate: skeleton and features");
  }
  if (!(d->units_per_metre >= 0.0) || !(d->tolerance >= 0.0) || !(d->smooth_sigma2 >= 0.0) ||
      !tplvm__all_finite(&d->units_per_metre, 1) || !tplvm__all_finite(&d->tolerance, 1) ||
      !tplvm__all_finite(&d->smooth_sigma2, 1))
    return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_ANIMATE_SCALE,
                       "animate: units_per_metre, tolerance or smooth_sigma2");
  if (d->max_rounds < 0 || d->max_starts < 0)
    return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_COUNT, "animate: max_rounds or max_starts");
  for (i = 0; i < d->n_constraints; ++i) {
    const tplvm_constraint *c = &d->constraints[i];
    if (c->frame < 0 || c->frame >= d->T || c->joint < 0 || c->joint >= d->skeleton->n_joints ||
        !tplvm__flag_ok(c->end_site) || (c->end_site && !d->skeleton->joints[c->joint].has_end) ||
        !tplvm__all_finite(c->target, 3))
      return TPLVM__FAILI(ctx, TPLVM_ERR_INVALID_CONSTRAINT, "animate: constraint", i);
  }
  return TPLVM_OK;
}

/* Doubles of workspace beyond the variables and the optimiser's. */
static size_t tplvm__anim_doubles(const tplvm_animate_desc *d) {
  const tplvm_gplvm *m = d->model;
  size_t T = (size_t)d->T, D = (size_t)m->d, Q = (size_t)m->q, nc = (size_t)d->skeleton->n_channels,
         nj = (size_t)d->skeleton->n_joints, nk = (size_t)d->n_constraints;
  return tplvm__inf_scratch(m, d->T) + D + T * D + 8 * T + 5 * nc + 12 * nj + 6 * nk + nk +
         (T * (D + Q) + 3) + T * (D + Q);
}

/* Carve the workspace and set the fixed parts of A. */
static double *tplvm__anim_setup(tplvm__anim *A, const tplvm_animate_desc *d, double *p) {
  const tplvm_gplvm *m = d->model;
  int nc = d->skeleton->n_channels, nj = d->skeleton->n_joints, i, j, c;
  int *order;
  double vmean = 0.0;
  memset(A, 0, sizeof *A);
  A->in.m = m;
  A->in.act = d->activity;
  tplvm__inf_carve(&A->in, p, d->T);
  tplvm__kernel_plan(&m->kernel, &A->in.pplan);
  tplvm__kernel_plan(&m->dkern[d->activity], &A->in.dplan);
  p += tplvm__inf_scratch(m, d->T);
  A->f = d->features;
  A->sk = d->skeleton;
  A->k = d->constraints;
  A->T = d->T;
  A->D = m->d;
  A->Q = m->q;
  A->nk = d->n_constraints;
  A->inv_s2s = 1.0 / (d->smooth_sigma2 > 0.0 ? d->smooth_sigma2 : 1.0);
  A->var = p;
  p += A->D;
  A->z = p;
  p += (size_t)A->T * A->D;
  A->ph = p;
  p += 4 * (size_t)A->T;
  A->gph = p;
  p += 4 * (size_t)A->T;
  A->q = p;
  p += nc;
  A->gq = p;
  p += nc;
  A->jac = p;
  p += 3 * (size_t)nc;
  A->pos = p;
  p += 3 * (size_t)nj;
  A->rot = p;
  p += 9 * (size_t)nj;
  A->lam = p;
  p += 3 * (size_t)A->nk;
  A->res = p;
  p += 3 * (size_t)A->nk;
  order = (int *)p;
  p += A->nk; /* an int fits in a double's room */
  A->gtmp = p;
  p += (size_t)A->T * (A->D + A->Q) + 3;
  for (c = 0; c < A->D; ++c) { /* sigma_j^2 of L_smooth, floored at 1e-6 of the mean */
    double s2 = 0.0;
    for (i = 0; i < m->n; ++i) s2 += m->y[(size_t)i * A->D + c] * m->y[(size_t)i * A->D + c];
    A->var[c] = s2 / m->n;
    vmean += A->var[c] / A->D;
  }
  for (c = 0; c < A->D; ++c)
    if (A->var[c] < 1e-6 * vmean || A->var[c] <= 0.0) A->var[c] = vmean > 0.0 ? 1e-6 * vmean : 1.0;
  for (i = 0; i < A->nk; ++i) { /* insertion sort of the constraints by frame, stable */
    int v = i;
    for (j = i; j > 0 && A->k[order[j - 1]].frame > A->k[v].frame; --j) order[j] = order[j - 1];
    order[j] = v;
  }
  A->order = order;
  return p; /* the rest: T x Q and T x D for the start's search */
}

/* Score a candidate start (ys T x D features, xs T x Q): place it rigidly (heading and
   horizontal shift, least squares in closed form) on the constraints; keep it in v when its
   sum of squared residuals beats *best. */
static int tplvm__anim_try(tplvm__anim *A, const double *ys, const double *xs, double *v,
                           double *best, double *worst_out) {
  const tplvm_features *f = A->f;
  int k, fw = (f->u + 1) % 3, sd = (f->u + 2) % 3, c;
  double ca[2] = {0, 0}, cb[2] = {0, 0}, sdot = 0.0, scr = 0.0, phi, cp, sp, tr[2], score = 0.0,
         worst = 0.0, zero[3] = {0, 0, 0};
  for (k = 0; k < A->nk; ++k) A->lam[3 * k] = A->lam[3 * k + 1] = A->lam[3 * k + 2] = 0.0;
  A->mu = 0.0;
  tplvm__anim_constraints(A, ys, zero, NULL, NULL); /* residuals at start 0: positions - u */
  for (k = 0; k < A->nk; ++k) {
    const double *u = A->k[k].target, *rk = A->res + 3 * k;
    ca[0] += (rk[fw] + u[fw]) / A->nk;
    ca[1] += (rk[sd] + u[sd]) / A->nk;
    cb[0] += u[fw] / A->nk;
    cb[1] += u[sd] / A->nk;
  }
  for (k = 0; k < A->nk; ++k) {
    const double *u = A->k[k].target, *rk = A->res + 3 * k;
    double a0 = rk[fw] + u[fw] - ca[0], a1 = rk[sd] + u[sd] - ca[1], b0 = u[fw] - cb[0],
           b1 = u[sd] - cb[1];
    sdot += a0 * b0 + a1 * b1;
    scr += a0 * b1 - a1 * b0;
  }
  phi = (sdot == 0.0 && scr == 0.0) ? 0.0 : atan2(scr, sdot);
  cp = cos(phi);
  sp = sin(phi);
  tr[0] = cb[0] - (cp * ca[0] - sp * ca[1]);
  tr[1] = cb[1] - (sp * ca[0] + cp * ca[1]);
  for (k = 0; k < A->nk; ++k) {
    const double *u = A->k[k].target, *rk = A->res + 3 * k;
    double a0 = rk[fw] + u[fw], a1 = rk[sd] + u[sd], e0 = cp * a0 - sp * a1 + tr[0] - u[fw],
           e1 = sp * a0 + cp * a1 + tr[1] - u[sd], e = e0 * e0 + e1 * e1 + rk[f->u] * rk[f->u];
    score += e;
    if (e > worst) worst = e;
  }
  if (!(score < *best)) return 0;
  *best = score;
  *worst_out = sqrt(worst);
  memcpy(v, ys, (size_t)A->T * A->D * sizeof(double));
  memcpy(v + (size_t)A->T * A->D, xs, (size_t)A->T * A->Q * sizeof(double));
  c = A->T * (A->D + A->Q);
  v[c] = tr[0];
  v[c + 1] = tr[1];
  v[c + 2] = phi / TPLVM__DEG;
  return 1;
}

/* The start: simulations from training points (the paper's), and windows of T consecutive
   training frames within a sequence; the candidate closest to the constraints wins. */
static tplvm_result tplvm__anim_start(tplvm__anim *A, const tplvm_animate_desc *d, double *v,
                                      double *xs, double *ys, int *best_frame, int *window,
                                      double *best_res) {
  const tplvm_gplvm *m = A->in.m;
  int n = m->n, stride, i, s, t, c;
  int starts = d->max_starts > 0 ? d->max_starts : n;
  double best = HUGE_VAL;
  tplvm_result r;
  stride = (n + starts - 1) / starts;
  for (i = 0; i < n; i += stride) {
    if ((r = tplvm_gplvm_simulate(m, m->x + (size_t)i * m->q, A->T - 1, NULL, xs, NULL)) < 0)
      return r;
    if ((r = tplvm_gplvm_predict(m, A->T, xs, (size_t)m->q, ys, (size_t)A->D, NULL, 0)) < 0)
      return r;
    if (tplvm__anim_try(A, ys, xs, v, &best, best_res)) {
      *best_frame = i;
      *window = 0;
    }
  }
  for (s = 0; s < m->n_seq; ++s)
    for (i = m->seq_start[s]; i + A->T <= m->seq_start[s] + m->seq_len[s]; ++i) {
      for (t = 0; t < A->T; ++t)
        for (c = 0; c < A->D; ++c)
          ys[(size_t)t * A->D + c] = m->y[(size_t)(i + t) * A->D + c] * m->scale[c] + m->mean[c];
      memcpy(xs, m->x + (size_t)i * m->q, (size_t)A->T * m->q * sizeof(double));
      if (tplvm__anim_try(A, ys, xs, v, &best, best_res)) {
        *best_frame = i;
        *window = 1;
      }
    }
  return best < HUGE_VAL ? TPLVM_OK : TPLVM_ERR_NOT_FINITE;
}

static double tplvm__anim_maxres(const tplvm__anim *A) {
  double w = 0.0;
  int k;
  for (k = 0; k < A->nk; ++k) {
    const double *r = A->res + 3 * k;
    double e = sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2]);
    if (e > w) w = e;
  }
  return w;
}

/* Size of the skeleton at rest: the largest distance of a joint from the root. */
static double tplvm__anim_size(const tplvm__anim *A) {
  int j, c;
  double s = 0.0;
  memset(A->q, 0, (size_t)A->sk->n_channels * sizeof(double));
  tplvm__fk_run(A->sk, A->q, A->pos, A->rot);
  for (j = 0; j < A->sk->n_joints; ++j) {
    double e = 0.0;
    for (c = 0; c < 3; ++c) e += (A->pos[3 * j + c] - A->pos[c]) * (A->pos[3 * j + c] - A->pos[c]);
    if (e > s) s = e;
  }
  return s > 0.0 ? sqrt(s) : 1.0;
}

TPLVM_DEF tplvm_result tplvm_animate(const tplvm_animate_desc *d, tplvm_real *y, size_t ldy,
                                     tplvm_real *x, size_t ldx, tplvm_root_state *start,
                                     tplvm_animate_info *report) {
  const tplvm_context *ctx = d && d->model ? &d->model->ctx : NULL; /* the model's */
  tplvm__anim A;
  tplvm_lbfgs_param prm;
  tplvm_result r;
  size_t nv, wbytes, nd;
  double *blk, *v, *vb, *xs, *ys, tol, prev = HUGE_VAL, res = HUGE_VAL, bres = HUGE_VAL, size,
                                       mu_max, bl[3] = {0, 0, 0};
  int t, c, round, rounds, best_frame = 0, window = 0, fw, sd;
  double start_res = 0.0;
  void *work;
  if ((r = tplvm__anim_check(d, "animate: desc, model, features, skeleton or constraints NULL")) <
      0)
    return r;
  if (!y || !start) return TPLVM__FAIL(ctx, TPLVM_ERR_NULL_ARGUMENT, "animate: y or start");
  if (ldy < (size_t)d->model->d || (x && ldx < (size_t)d->model->q))
    return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_STRIDE, "animate: leading dimension");
  if (d->param)
    prm = *d->param;
  else {
    tplvm_lbfgs_param_init(&prm);
    prm.max_iterations = 500;
  }
  if ((r = tplvm_lbfgs_param_validate(&prm)) < 0) return TPLVM__FAIL(ctx, r, tplvm__lbfgs_field(r));
  nv = (size_t)d->T * (d->model->d + d->model->q) + 3;
  wbytes = tplvm_lbfgs_workspace_size((int)nv, prm.m);
  nd = tplvm__anim_doubles(d);
  if (!wbytes || !tplvm__size_ok(nd + nv, 1, sizeof(double)))
    return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_SIZE, "animate: too large");
  blk = (double *)tplvm__alloc(ctx, (nd + 2 * nv) * sizeof(double) + wbytes);
  if (!blk) return TPLVM__FAIL(ctx, TPLVM_ERR_OUT_OF_MEMORY, "animate: workspace");
  v = blk;
  vb = blk + nv; /* the best round's variables */
  xs = tplvm__anim_setup(&A, d, blk + 2 * nv);
  ys = xs + (size_t)d->T * d->model->q;
  work = ys + (size_t)d->T * d->model->d;
  A.progress = d->progress;
  A.puser = d->user;
  r = tplvm__anim_start(&A, d, v, xs, ys, &best_frame, &window, &start_res);
  memcpy(vb, v, nv * sizeof(double));
  tol = d->tolerance > 0.0 ? d->tolerance
                           : 1e-3 * (d->units_per_metre > 0.0 ? d->units_per_metre : 1.0);
  rounds = d->max_rounds > 0 ? d->max_rounds : 15;
  size = tplvm__anim_size(&A);
  A.mu = 1e4 / (size * size);
  mu_max = 1e10 / (size * size);
  memset(A.lam, 0, 3u * A.nk * sizeof(double));
  for (round = 0; r >= 0 && round < rounds; ++round) {
    r = tplvm_lbfgs(ctx, (int)nv, v, NULL, tplvm__anim_eval,
                    d->progress ? tplvm__anim_progress : NULL, &A, &prm, work, NULL);
    if (r < 0) break;
    tplvm__anim_eval(&A, v, A.gtmp, (int)nv);
    res = tplvm__anim_maxres(&A);
    if (res < bres) { /* keep the best round */
      bres = res;
      memcpy(vb, v, nv * sizeof(double));
      bl[0] = A.lp;
      bl[1] = A.ld;
      bl[2] = A.ls;
    }
    if (r == TPLVM_CANCELLED || res <= tol) {
      ++round;
      break;
    }
    for (c = 0; c < 3 * A.nk; ++c) A.lam[c] += A.mu * A.res[c];
    /* capped: past it the penalty only makes the problem stiff (rounds cut short by their
       iteration limit would otherwise raise it without end) */
    if (res > 0.25 * prev && A.mu < mu_max) A.mu *= 10.0;
    prev = res;
  }
  if (r < 0) {
    tplvm__free(ctx, blk);
    return TPLVM__FAIL(ctx, r, "animate");
  }
  for (t = 0; t < d->T; ++t) {
    memcpy(y + (size_t)t * ldy, vb + (size_t)t * A.D, (size_t)A.D * sizeof(double));
    if (x)
      memcpy(x + (size_t)t * ldx, vb + (size_t)d->T * A.D + (size_t)t * A.Q,
             (size_t)A.Q * sizeof(double));
  }
  v = vb;
  res = bres;
  fw = (A.f->u + 1) % 3;
  sd = (A.f->u + 2) % 3;
  memset(start, 0, sizeof *start);
  c = d->T * (A.D + A.Q);
  start->position[fw] = v[c];
  start->position[sd] = v[c + 1];
  start->heading = v[c + 2];
  if (report) {
    report->max_residual = res;
    report->l_pose = bl[0];
    report->l_dyn = bl[1];
    report->l_smooth = bl[2];
    report->rounds = round;
    report->evaluations = A.evals;
    report->start_frame = best_frame;
    report->start_window = window;
    report->start_residual = start_res;
  }
  tplvm__free(ctx, blk);
  return res <= tol ? TPLVM_OK : (r == TPLVM_CANCELLED ? TPLVM_CANCELLED : TPLVM_STOP_RESIDUAL);
}

TPLVM_DEF tplvm_result tplvm_animate_objective(const tplvm_animate_desc *d, const tplvm_real *v,
                                               tplvm_real mu, tplvm_real *f, tplvm_real *grad) {
  tplvm__anim A;
  tplvm_result r;
  size_t nv, nd;
  double *blk, val;
  if ((r = tplvm__anim_check(
           d, "animate_objective: desc, model, features, skeleton or constraints NULL")) < 0)
    return r;
  if (!v || !f)
    return TPLVM__FAIL(&d->model->ctx, TPLVM_ERR_NULL_ARGUMENT, "animate_objective: v or f NULL");
  if (!(mu >= 0.0) || !tplvm__all_finite(&mu, 1))
    return TPLVM__FAIL(&d->model->ctx, TPLVM_ERR_INVALID_PENALTY, "animate_objective: mu");
  nv = (size_t)d->T * (d->model->d + d->model->q) + 3;
  if (!tplvm__all_finite(v, nv))
    return TPLVM__FAIL(&d->model->ctx, TPLVM_ERR_NOT_FINITE, "animate_objective: v not finite");
  nd = tplvm__anim_doubles(d);
  blk = (double *)tplvm__alloc(&d->model->ctx, (nd + nv) * sizeof(double));
  if (!blk)
    return TPLVM__FAIL(&d->model->ctx, TPLVM_ERR_OUT_OF_MEMORY, "animate_objective: scratch");
  tplvm__anim_setup(&A, d, blk);
  A.mu = mu;
  memset(A.lam, 0, 3u * A.nk * sizeof(double));
  val = tplvm__anim_eval(&A, v, grad ? grad : blk + nd, (int)nv);
  tplvm__free(&d->model->ctx, blk);
  *f = val;
  return TPLVM_OK;
}

/* ============================================================================================
   >>impl-runtime
   ============================================================================================ */

struct tplvm_runtime {
  tplvm_context ctx;
  int n, d, q, n_act, diff;
  tplvm_kernel kernel, dkern[TPLVM_MAX_ACTIVITIES];
  int act_off[TPLVM_MAX_ACTIVITIES + 1];
  int mix_n[TPLVM_MAX_ACTIVITIES];
  size_t mix_xo[TPLVM_MAX_ACTIVITIES], mix_lo[TPLVM_MAX_ACTIVITIES]; /* each activity's tables */
  double *block;
  double *mean, *scale, *x, *dxt, *da;            /* saved */
  double *mix_xt, *mix_linv;                      /* saved: the mixture subsets (q x mix_n[a] and
                                                  packed rows of L^-1 each, at mix_xo, mix_lo) */
  double *xt, *dat;                               /* derived: X^T, (K_a^-1 Z_a)^T */
  double *alpha_p;                                /* saved: K^-1 Y, rows padded to dp (zeros) */
  tplvm__kplan plan, dplan[TPLVM_MAX_ACTIVITIES]; /* derived: natural hyperparameters */
  int dp;                                         /* row stride of alpha_p: D, or from 8 on D
                                                  rounded up to a multiple of 8 (AVX-512) */
  size_t scr;                                     /* derived: doubles of step scratch */
  /* start states: the first latent point of each training sequence, each activity's mean */
  int n_seq;
  int *seq_act;              /* n_seq */
  double *seq_x0, *act_mean; /* n_seq x q, n_act x q */
  /* optional: what an engine needs to drive a skeleton from the file alone */
  double frame_time; /* seconds per frame, 0 when not known */
  char names[TPLVM_MAX_ACTIVITIES][TPLVM_NAME_MAX];
  tplvm_features *feat; /* feature mapping, NULL when none */
  tplvm_motion *skel;   /* skeleton (no frames), NULL when none */
};

struct tplvm_runtime_state {
  const tplvm_runtime *rt;   /* the runtime it was laid out for */
  int frame;                 /* frames since the start; -1 before one */
  double root_p[3], root_h;  /* the root's world position and heading at this frame */
  double *x, *w, *pose, *ch; /* latent point, weights, pose features, channels */
  double *ch_next;           /* where an advance decodes, swapped with ch when it succeeds */
  double *spare;             /* dp: a stateless step's pose before it is known finite */
  double *scr;               /* kernel rows and the pose accumulator */
};

/* File format, version 2:
     "TPLVMRT\0", u32 version, sections, u64 checksum
     CORE  (required, first) n, d, q, activities, differences, the pose kernel and each
           activity's dynamics kernel, the activities' pair offsets, then (f64) the data mean
           and scale, X, K^-1 Y, each activity's dynamics inputs and K_a^-1 Z_a, and per
           activity its mixture subset (u32 size, inputs, packed rows of L^-1)
     STRT  start states: u32 sequences, each one's activity and first latent point, then each
           activity's mean latent point
     META  frame time, each activity's name
     FEAT  the feature mapping (as tplvm_features_save's FEAT section)
     SKEL  the skeleton (as in tplvm_features_save's file)
   Version 1 files are a CORE body alone between the version and the checksum; they load
   without start sequences, each activity's mean taken as zero. Sections with other tags are
   skipped (newer writers may add some). */
#define TPLVM__RT_VERSION 2u
static const unsigned char tplvm__rt_magic[8] = {'T', 'P', 'L', 'V', 'M', 'R', 'T', 0};
#define TPLVM__SEC_CORE TPLVM__TAG('C', 'O', 'R', 'E')
#define TPLVM__SEC_STRT TPLVM__TAG('S', 'T', 'R', 'T')
#define TPLVM__SEC_META TPLVM__TAG('M', 'E', 'T', 'A')
#define TPLVM__SEC_FEAT TPLVM__TAG('F', 'E', 'A', 'T')
#define TPLVM__SEC_SKEL TPLVM__TAG('S', 'K', 'E', 'L')

/* The most dynamics inputs a runtime file may describe (the file's length bounds them too). */
#define TPLVM__RT_MAX_BASIS (1 << 26)

/* Kernel rows are evaluated this many columns at a time, so a character's scratch does not
   grow with N: a crowd's states stay small and near the cache. */
#define TPLVM__RT_BLOCK 64

/* Doubles of scratch a step needs: kernel rows ((nodes + 2) x TPLVM__RT_BLOCK) for the pose
   GP, each activity's dynamics and its mixture subset (at most TPLVM__MIX_MAX columns), and
   the pose accumulator after them. */
static size_t tplvm__rt_scratch(const tplvm_runtime *rt) {
  int a, nodes = rt->kernel.n_nodes;
  for (a = 0; a < rt->n_act; ++a)
    if (rt->dkern[a].n_nodes > nodes) nodes = rt->dkern[a].n_nodes;
  return (size_t)(nodes + 2) *
             (TPLVM__RT_BLOCK > TPLVM__MIX_MAX ? TPLVM__RT_BLOCK : TPLVM__MIX_MAX) +
         (size_t)rt->dp + 8u;
}

/* The pose accumulator's place in a step's scratch (rt->scr doubles, set by derive). */
static double *tplvm__rt_acc(const tplvm_runtime *rt, double *scr) {
  return scr + rt->scr - (size_t)rt->dp - 8u;
}

/* The runtime's arrays for its sizes (n, d, q, n_act, act_off set): counted, or laid out. */
static size_t tplvm__rt_layout(tplvm_runtime *rt, double *base) {
  size_t np = (size_t)rt->act_off[rt->n_act], n = (size_t)rt->n, q = (size_t)rt->q;
  tplvm__carve c;
  size_t nx = 0, nl = 0;
  int a;
  for (a = 0; a < rt->n_act; ++a) { /* the mixture tables at their sizes (memory ~ the file) */
    size_t sn = (size_t)rt->mix_n[a];
    rt->mix_xo[a] = nx;
    rt->mix_lo[a] = nl;
    nx += sn * q;
    nl += sn * (sn + 1) / 2;
  }
  c.base = base;
  c.at = 0;
  rt->dp = rt->d < 8 ? rt->d : (rt->d + 7) / 8 * 8; /* small D: no padding, no 8-lane path */
  rt->mean = tplvm__take(&c, (size_t)rt->d);
  rt->scale = tplvm__take(&c, (size_t)rt->d);
  rt->x = tplvm__take(&c, n * q);
  rt->dxt = tplvm__take(&c, np * q);
  rt->da = tplvm__take(&c, np * q);
  rt->mix_xt = tplvm__take(&c, nx);
  rt->mix_linv = tplvm__take(&c, nl);
  rt->xt = tplvm__take(&c, n * q);
  rt->dat = tplvm__take(&c, np * q);
  rt->alpha_p = tplvm__take64(&c, n * rt->dp);
  return c.at;
}

/* Allocate the arrays for rt's sizes. */
static tplvm_result tplvm__rt_alloc(tplvm_runtime *rt) {
  rt->block = (double *)tplvm__alloc(&rt->ctx, tplvm__rt_layout(rt, NULL) * sizeof(double));
  if (!rt->block) return TPLVM_ERR_OUT_OF_MEMORY;
  tplvm__rt_layout(rt, rt->block);
  return TPLVM_OK;
}

/* The start-state arrays for n_seq sequences: counted, or laid out from base. */
static size_t tplvm__rt_layout_starts(tplvm_runtime *rt, double *base) {
  tplvm__carve c;
  c.base = base;
  c.at = 0;
  rt->seq_x0 = tplvm__take(&c, (size_t)rt->n_seq * rt->q);
  rt->act_mean = tplvm__take(&c, (size_t)rt->n_act * rt->q);
  rt->seq_act = tplvm__take_ints(&c, (size_t)rt->n_seq);
  return c.at;
}

static tplvm_result tplvm__rt_alloc_starts(tplvm_runtime *rt) {
  double *b = (double *)tplvm__alloc(&rt->ctx, tplvm__rt_layout_starts(rt, NULL) * sizeof(double));
  if (!b) return TPLVM_ERR_OUT_OF_MEMORY;
  tplvm__rt_layout_starts(rt, b); /* seq_x0 is the block's start: the destroy frees it */
  return TPLVM_OK;
}

/* Arrays derived from the saved ones: X^T for the pose kernel row, each activity's K_a^-1 Z_a
   transposed (q x n_a) so the mean is Q contiguous dot products, and the padding of K^-1 Y's
   rows (zeros), kept whole so the pose reads it with aligned, unmasked loads. */
static void tplvm__rt_derive(tplvm_runtime *rt) {
  int a, j;
  tplvm__kernel_plan(&rt->kernel, &rt->plan); /* the exp of the log hyperparameters, once */
  for (a = 0; a < rt->n_act; ++a) tplvm__kernel_plan(&rt->dkern[a], &rt->dplan[a]);
  for (j = 0; j < rt->n; ++j) {
    double *r = rt->alpha_p + (size_t)j * rt->dp;
    for (a = rt->d; a < rt->dp; ++a) r[a] = 0.0;
  }
  tplvm__transpose(rt->n, rt->q, rt->x, (size_t)rt->q, rt->xt, (size_t)rt->n);
  for (a = 0; a < rt->n_act; ++a) {
    size_t off = (size_t)rt->act_off[a] * rt->q;
    int na = rt->act_off[a + 1] - rt->act_off[a];
    tplvm__transpose(na, rt->q, rt->da + off, (size_t)rt->q, rt->dat + off, (size_t)na);
  }
  rt->scr = tplvm__rt_scratch(rt);
}

TPLVM_DEF void tplvm_runtime_destroy(tplvm_runtime *rt) {
  tplvm_context ctx;
  if (!rt) return;
  ctx = rt->ctx;
  tplvm_features_destroy(rt->feat);
  tplvm_motion_destroy(rt->skel);
  tplvm__free(&ctx, rt->seq_x0);
  tplvm__free(&ctx, rt->block);
  tplvm__free(&ctx, rt);
}

/* Each activity's mean latent point over the frames of its sequences (zero without frames). */
static void tplvm__rt_means(tplvm_runtime *rt, const tplvm_gplvm *m) {
  int a, s, t, c, q = rt->q;
  for (a = 0; a < rt->n_act; ++a) {
    double *mu = rt->act_mean + (size_t)a * q;
    int cnt = 0;
    for (c = 0; c < q; ++c) mu[c] = 0.0;
    for (s = 0; s < m->n_seq; ++s)
      if (m->seq_act[s] == a)
        for (t = 0; t < m->seq_len[s]; ++t, ++cnt)
          for (c = 0; c < q; ++c) mu[c] += m->x[(size_t)(m->seq_start[s] + t) * q + c];
    if (cnt)
      for (c = 0; c < q; ++c) mu[c] /= cnt;
  }
}

static int tplvm__name_ok(const char *s) { return s && memchr(s, 0, TPLVM_NAME_MAX) != NULL; }

TPLVM_DEF tplvm_result tplvm_runtime_create(const tplvm_context *ctx, const tplvm_gplvm *m,
                                            const tplvm_runtime_desc *desc, tplvm_runtime **out) {
  tplvm_runtime *rt;
  tplvm_result r;
  int q, a, s;
  size_t np;
  if (!m || !out) return TPLVM__FAIL(ctx, TPLVM_ERR_NULL_ARGUMENT, "runtime_create: m or out NULL");
  if (!m->n_act) return TPLVM__FAIL(ctx, TPLVM_ERR_NO_DYNAMICS, "runtime: model has no dynamics");
  if (desc) {
    if (desc->skeleton && !desc->features)
      return TPLVM__FAIL(ctx, TPLVM_ERR_NO_FEATURES,
                         "runtime: a skeleton needs its feature mapping");
    if (desc->features && desc->features->dim != m->d)
      return TPLVM__FAIL(ctx, TPLVM_ERR_SKELETON_MISMATCH,
                         "runtime: features are not the model's data");
    if (desc->skeleton && (r = tplvm__feat_match(desc->features, desc->skeleton)) < 0)
      return TPLVM__FAIL(ctx, r, "runtime: skeleton and features");
    if (!(desc->frame_time >= 0.0 && desc->frame_time <= 3600.0))
      return TPLVM__FAIL(ctx, TPLVM_ERR_INVALID_FRAME_TIME, "runtime: frame_time");
    if (desc->activity_names)
      for (a = 0; a < m->n_act; ++a)
        if (!tplvm__name_ok(desc->activity_names[a]))
          return TPLVM__FAILI(ctx, TPLVM_ERR_INVALID_NAME, "runtime: activity_names", a);
  }
  q = m->q;
  rt = (tplvm_runtime *)tplvm__alloc(ctx, sizeof *rt);
  if (!rt) return TPLVM__FAIL(ctx, TPLVM_ERR_OUT_OF_MEMORY, "runtime: object");
  memset(rt, 0, sizeof *rt);
  if (ctx) rt->ctx = *ctx;
  rt->n = m->pb_n; /* the GPs' bases: training points, or a sparse model's inducing inputs */
  rt->d = m->d;
  rt->q = q;
  rt->n_act = m->n_act;
  rt->diff = m->diff;
  rt->n_seq = m->n_seq;
  memcpy(rt->act_off, m->db_off, sizeof rt->act_off);
  memcpy(rt->mix_n, m->mix_n, sizeof rt->mix_n); /* sizes the mixture tables */
  r = tplvm__rt_alloc(rt);
  if (r == TPLVM_OK) r = tplvm__rt_alloc_starts(rt);
  if (r == TPLVM_OK && desc && desc->features) r = tplvm__feat_copy(ctx, desc->features, &rt->feat);
  if (r == TPLVM_OK && desc && desc->skeleton) r = tplvm__skel_copy(ctx, desc->skeleton, &rt->skel);
  if (r < 0) {
    tplvm_runtime_destroy(rt);
    return TPLVM__FAIL(ctx, r, "runtime_create: arrays and copies");
  }
  np = (size_t)m->db_off[m->n_act];
  rt->kernel = m->kernel;
  memcpy(rt->dkern, m->dkern, sizeof rt->dkern);
  memcpy(rt->mean, m->mean, (size_t)m->d * sizeof(double));
  memcpy(rt->scale, m->scale, (size_t)m->d * sizeof(double));
  memcpy(rt->x, m->sp_m ? m->z : m->x, (size_t)m->pb_n * q * sizeof(double));
  for (a = 0; a < m->pb_n; ++a)
    memcpy(rt->alpha_p + (size_t)a * rt->dp, m->post_alpha + (size_t)a * m->d,
           (size_t)m->d * sizeof(double));
  memcpy(rt->dxt, m->dpost_xt, np * q * sizeof(double));
  memcpy(rt->da, m->dpost_a, np * q * sizeof(double));
  for (a = 0; a < m->n_act; ++a) {
    size_t sn = (size_t)m->mix_n[a];
    memcpy(rt->mix_xt + rt->mix_xo[a], m->mix_xt + (size_t)a * TPLVM__MIX_MAX * q,
           sn * q * sizeof(double));
    memcpy(rt->mix_linv + rt->mix_lo[a], m->mix_linv + (size_t)a * TPLVM__MIX_PACKED,
           sn * (sn + 1) / 2 * sizeof(double));
  }
  for (s = 0; s < m->n_seq; ++s) {
    rt->seq_act[s] = m->seq_act[s];
    memcpy(rt->seq_x0 + (size_t)s * q, m->x + (size_t)m->seq_start[s] * q,
           (size_t)q * sizeof(double));
  }
  tplvm__rt_means(rt, m);
  if (desc) {
    rt->frame_time = desc->frame_time;
    if (!rt->frame_time && desc->skeleton) rt->frame_time = desc->skeleton->frame_time;
    if (desc->activity_names)
      for (a = 0; a < m->n_act; ++a) strcpy(rt->names[a], desc->activity_names[a]);
  }
  tplvm__rt_derive(rt);
  *out = rt;
  return TPLVM_OK;
}

TPLVM_DEF tplvm_result tplvm_runtime_from_model(const tplvm_context *ctx, const tplvm_gplvm *m,
                                                tplvm_runtime **out) {
  return tplvm_runtime_create(ctx, m, NULL, out);
}

/* ---- the file's sections ---- */

static void tplvm__rt_io_core(tplvm__io *io, void *obj) {
  tplvm_runtime *rt = (tplvm_runtime *)obj;
  int a, sn;
  size_t np;
  tplvm__io_int(io, &rt->n, 1, 1 << 24); /* 1: a sparse model's single inducing input */
  tplvm__io_int(io, &rt->d, 1, 1 << 20);
  tplvm__io_int(io, &rt->q, 1, TPLVM_MAX_LATENT);
  tplvm__io_int(io, &rt->n_act, 1, TPLVM_MAX_ACTIVITIES);
  tplvm__io_int(io, &rt->diff, 0, 1);
  if (io->reading && io->err == TPLVM_OK && rt->q > rt->d) tplvm__io_bad(io, TPLVM_ERR_CORRUPT);
  if (io->err != TPLVM_OK) return;
  tplvm__io_kernel(io, &rt->kernel);
  for (a = 0; a < rt->n_act; ++a) tplvm__io_kernel(io, &rt->dkern[a]);
  if (io->reading && io->err == TPLVM_OK) /* an RBF_ARD leaf must take the latent points */
    for (a = -1; a < rt->n_act; ++a)
      if (!tplvm__kernel_dims_ok(a < 0 ? &rt->kernel : &rt->dkern[a], rt->q))
        tplvm__io_bad(io, TPLVM_ERR_CORRUPT);
  tplvm__io_int(io, &rt->act_off[0], 0, 0);
  for (a = 1; a <= rt->n_act && io->err == TPLVM_OK; ++a) /* pairs, or inducing inputs */
    tplvm__io_int(io, &rt->act_off[a], rt->act_off[a - 1], TPLVM__RT_MAX_BASIS);
  if (io->err != TPLVM_OK) return;
  np = (size_t)rt->act_off[rt->n_act];
  tplvm__io_f64s(io, rt->mean, (size_t)rt->d, 1);
  tplvm__io_f64s(io, rt->scale, (size_t)rt->d, 1);
  tplvm__io_f64s(io, rt->x, (size_t)rt->n * rt->q, 1);
  for (a = 0; a < rt->n && io->err == TPLVM_OK; ++a) /* K^-1 Y, row by row without padding */
    tplvm__io_f64s(io, rt->alpha_p ? rt->alpha_p + (size_t)a * rt->dp : NULL, (size_t)rt->d, 1);
  tplvm__io_f64s(io, rt->dxt, np * rt->q, 1);
  tplvm__io_f64s(io, rt->da, np * rt->q, 1);
  for (a = 0; a < rt->n_act && io->err == TPLVM_OK; ++a) {
    int na = rt->act_off[a + 1] - rt->act_off[a];
    sn = rt->mix_n[a];
    tplvm__io_int(io, &sn, na ? 1 : 0, na < TPLVM__MIX_MAX ? na : TPLVM__MIX_MAX);
    rt->mix_n[a] = sn;
    tplvm__io_f64s(io, rt->mix_xt ? rt->mix_xt + rt->mix_xo[a] : NULL, (size_t)sn * rt->q, 1);
    tplvm__io_f64s(io, rt->mix_linv ? rt->mix_linv + rt->mix_lo[a] : NULL,
                   (size_t)sn * (sn + 1) / 2, 1);
  }
}

static void tplvm__rt_io_starts(tplvm__io *io, void *obj) {
  tplvm_runtime *rt = (tplvm_runtime *)obj;
  tplvm__io_int(io, &rt->n_seq, 0, rt->n / 2); /* 0: from a version-1 file */
  if (io->err != TPLVM_OK) return;
  tplvm__io_ints(io, rt->seq_act, (size_t)rt->n_seq, 0, rt->n_act - 1);
  tplvm__io_f64s(io, rt->seq_x0, (size_t)rt->n_seq * rt->q, 1);
  tplvm__io_f64s(io, rt->act_mean, (size_t)rt->n_act * rt->q, 1);
}

static void tplvm__rt_io_meta(tplvm__io *io, void *obj) {
  tplvm_runtime *rt = (tplvm_runtime *)obj;
  int a;
  tplvm__io_real(io, &rt->frame_time, 0.0, 3600.0);
  for (a = 0; a < rt->n_act; ++a) tplvm__io_str(io, rt->names[a], TPLVM_NAME_MAX);
}

static void tplvm__rt_io_feat(tplvm__io *io, void *obj) {
  tplvm__feat_io(io, (tplvm_features *)obj);
}
static void tplvm__rt_io_skel(tplvm__io *io, void *obj) { tplvm__skel_io(io, (tplvm_motion *)obj); }

static void tplvm__rt_write(tplvm__io *io, const void *obj) {
  tplvm_runtime *rt = (tplvm_runtime *)(uintptr_t)obj; /* the writer only reads it */
  tplvm__io_put_head(io, tplvm__rt_magic, TPLVM__RT_VERSION);
  tplvm__io_put_section(io, TPLVM__SEC_CORE, tplvm__rt_io_core, rt);
  tplvm__io_put_section(io, TPLVM__SEC_STRT, tplvm__rt_io_starts, rt);
  tplvm__io_put_section(io, TPLVM__SEC_META, tplvm__rt_io_meta, rt);
  if (rt->feat) tplvm__io_put_section(io, TPLVM__SEC_FEAT, tplvm__rt_io_feat, rt->feat);
  if (rt->skel) tplvm__io_put_section(io, TPLVM__SEC_SKEL, tplvm__rt_io_skel, rt->skel);
  tplvm__io_put_checksum(io);
}

TPLVM_DEF tplvm_result tplvm_runtime_save(const tplvm_runtime *rt, void *buf, size_t cap,
                                          size_t *size) {
  tplvm_result r;
  if (!rt || !size)
    return TPLVM__FAIL(TPLVM__CTX(rt), TPLVM_ERR_NULL_ARGUMENT, "runtime_save: rt or size NULL");
  r = tplvm__io_save(tplvm__rt_write, rt, buf, cap, size);
  return r < 0 ? TPLVM__FAIL(&rt->ctx, r, "runtime: save buffer") : r;
}

/* Values the layout cannot check alone: positive scales, and each state inside the model. */
static tplvm_result tplvm__rt_check(const tplvm_runtime *rt) {
  int i;
  for (i = 0; i < rt->d; ++i)
    if (!(rt->scale[i] > 0.0)) return TPLVM_ERR_CORRUPT;
  if (rt->skel && tplvm__feat_match(rt->feat, rt->skel) < 0) return TPLVM_ERR_CORRUPT;
  if (rt->feat && rt->feat->dim != rt->d) return TPLVM_ERR_CORRUPT;
  return TPLVM_OK;
}

TPLVM_DEF tplvm_result tplvm_runtime_load(const tplvm_context *ctx, const void *buf, size_t size,
                                          tplvm_runtime **out) {
  tplvm__io io, core, sec[5];
  tplvm_runtime dry, *rt;
  tplvm_features fdry;
  tplvm_motion sdry;
  unsigned ver = 0;
  int have[5] = {0, 0, 0, 0, 0};
  tplvm_result r;
  static const unsigned tags[5] = {TPLVM__SEC_CORE, TPLVM__SEC_STRT, TPLVM__SEC_META,
                                   TPLVM__SEC_FEAT, TPLVM__SEC_SKEL};
  if (!buf || !out)
    return TPLVM__FAIL(ctx, TPLVM_ERR_NULL_ARGUMENT, "runtime_load: buf or out NULL");
  if ((r = tplvm__io_open(&io, buf, size, tplvm__rt_magic, TPLVM__RT_VERSION, 2, &ver)) < 0)
    return TPLVM__FAIL(ctx, r, "runtime: header");
  if (ver == 1) { /* a CORE body alone */
    tplvm__io_reader(&core, io.r + io.at, io.size - io.at);
    have[0] = 1;
    sec[0] = core;
  } else {
    if ((r = tplvm__io_sections(&io, tags, 5, sec, have)) < 0)
      return TPLVM__FAIL(ctx, r, "runtime: sections (CORE first, each once)");
    if (have[4] && !have[3])
      return TPLVM__FAIL(ctx, TPLVM_ERR_CORRUPT, "runtime: skeleton without features");
  }
  /* the dry pass: every section checked before anything is allocated */
  memset(&dry, 0, sizeof dry);
  if ((r = tplvm__io_run(&sec[0], tplvm__rt_io_core, &dry)) < 0)
    return TPLVM__FAIL(ctx, r, "runtime: core");
  if (have[1] && (r = tplvm__io_run(&sec[1], tplvm__rt_io_starts, &dry)) < 0)
    return TPLVM__FAIL(ctx, r, "runtime: start states");
  if (have[2] && (r = tplvm__io_run(&sec[2], tplvm__rt_io_meta, &dry)) < 0)
    return TPLVM__FAIL(ctx, r, "runtime: meta");
  memset(&fdry, 0, sizeof fdry);
  if (have[3] && (r = tplvm__io_run(&sec[3], tplvm__rt_io_feat, &fdry)) < 0)
    return TPLVM__FAIL(ctx, r, "runtime: features");
  memset(&sdry, 0, sizeof sdry);
  if (have[4] && (r = tplvm__io_run(&sec[4], tplvm__rt_io_skel, &sdry)) < 0)
    return TPLVM__FAIL(ctx, r, "runtime: skeleton");
  /* allocate, then store */
  rt = (tplvm_runtime *)tplvm__alloc(ctx, sizeof *rt);
  if (!rt) return TPLVM__FAIL(ctx, TPLVM_ERR_OUT_OF_MEMORY, "runtime: load");
  memset(rt, 0, sizeof *rt);
  if (ctx) rt->ctx = *ctx;
  rt->n = dry.n;
  rt->d = dry.d;
  rt->q = dry.q;
  rt->n_act = dry.n_act;
  memcpy(rt->act_off, dry.act_off, sizeof rt->act_off);
  memcpy(rt->mix_n, dry.mix_n, sizeof rt->mix_n); /* sizes the mixture tables */
  rt->n_seq = have[1] ? dry.n_seq : 0;
  r = tplvm__rt_alloc(rt);
  if (r == TPLVM_OK) r = tplvm__rt_alloc_starts(rt);
  if (r == TPLVM_OK && have[3]) r = tplvm__feat_alloc(ctx, &fdry, &rt->feat);
  if (r == TPLVM_OK && have[4]) r = tplvm__skel_alloc(ctx, &sdry, &rt->skel);
  if (r == TPLVM_OK) r = tplvm__io_run(&sec[0], tplvm__rt_io_core, rt);
  if (r == TPLVM_OK && have[1]) r = tplvm__io_run(&sec[1], tplvm__rt_io_starts, rt);
  if (r == TPLVM_OK && have[2]) r = tplvm__io_run(&sec[2], tplvm__rt_io_meta, rt);
  if (r == TPLVM_OK && have[3]) r = tplvm__io_run(&sec[3], tplvm__rt_io_feat, rt->feat);
  if (r == TPLVM_OK && have[4]) r = tplvm__io_run(&sec[4], tplvm__rt_io_skel, rt->skel);
  if (r == TPLVM_OK && have[3]) r = tplvm__feat_check(rt->feat);
  if (r == TPLVM_OK && have[4]) r = tplvm__skel_check(rt->skel) < 0 ? TPLVM_ERR_CORRUPT : TPLVM_OK;
  if (r == TPLVM_OK) r = tplvm__rt_check(rt);
  if (r < 0) {
    tplvm_runtime_destroy(rt);
    return TPLVM__FAIL(ctx, r, "runtime: load");
  }
  if (!have[1]) { /* version 1: no start states but the activity means of zero */
    rt->n_seq = 0;
    memset(rt->act_mean, 0, (size_t)rt->n_act * rt->q * sizeof(double));
  }
  tplvm__rt_derive(rt);
  *out = rt;
  return TPLVM_OK;
}

#ifndef TPLVM_NO_STDIO
TPLVM_DEF tplvm_result tplvm_runtime_save_file(const tplvm_runtime *rt, const char *path) {
  if (!rt || !path)
    return TPLVM__FAIL(TPLVM__CTX(rt), TPLVM_ERR_NULL_ARGUMENT,
                       "runtime_save_file: rt or path NULL");
  return tplvm__io_save_file(&rt->ctx, tplvm__rt_write, rt, path, "runtime_save_file: path");
}

static tplvm_result tplvm__runtime_load_any(const tplvm_context *ctx, const void *buf, size_t len,
                                            void *out) {
  return tplvm_runtime_load(ctx, buf, len, (tplvm_runtime **)out);
}

TPLVM_DEF tplvm_result tplvm_runtime_load_file(const tplvm_context *ctx, const char *path,
                                               tplvm_runtime **out) {
  if (!path || !out)
    return TPLVM__FAIL(ctx, TPLVM_ERR_NULL_ARGUMENT, "runtime_load_file: path or out NULL");
  return tplvm__io_load_file(ctx, path, tplvm__runtime_load_any, out, "runtime: read file");
}
#endif

TPLVM_DEF int tplvm_runtime_dims(const tplvm_runtime *rt, int *q, int *d, int *m) {
  if (!rt) return 0;
  if (q) *q = rt->q;
  if (d) *d = rt->d;
  if (m) *m = rt->n_act;
  return rt->n;
}

TPLVM_DEF tplvm_result tplvm_runtime_query(const tplvm_runtime *rt, tplvm_runtime_info *info) {
  if (!rt || !info)
    return TPLVM__FAIL(TPLVM__CTX(rt), TPLVM_ERR_NULL_ARGUMENT, "runtime_query: rt or info NULL");
  memset(info, 0, sizeof *info);
  info->n = rt->n;
  info->d = rt->d;
  info->q = rt->q;
  info->n_activities = rt->n_act;
  info->n_sequences = rt->n_seq;
  info->frame_time = rt->frame_time;
  info->has_features = rt->feat != NULL;
  info->has_skeleton = rt->skel != NULL;
  info->n_joints = rt->skel ? rt->skel->n_joints : 0;
  info->n_channels = rt->feat ? rt->feat->n_channels : 0;
  info->state_bytes = tplvm_runtime_state_size(rt);
  return TPLVM_OK;
}

TPLVM_DEF const char *tplvm_runtime_activity_name(const tplvm_runtime *rt, int activity) {
  if (!rt || activity < 0 || activity >= rt->n_act) return NULL;
  return rt->names[activity];
}
TPLVM_DEF const tplvm_features *tplvm_runtime_features(const tplvm_runtime *rt) {
  return rt ? rt->feat : NULL;
}
TPLVM_DEF const tplvm_motion *tplvm_runtime_skeleton(const tplvm_runtime *rt) {
  return rt ? rt->skel : NULL;
}

TPLVM_DEF tplvm_result tplvm_runtime_start_state(const tplvm_runtime *rt, int activity,
                                                 int sequence, tplvm_real *x) {
  int s, k = 0;
  if (!rt || !x)
    return TPLVM__FAIL(TPLVM__CTX(rt), TPLVM_ERR_NULL_ARGUMENT,
                       "runtime_start_state: rt or x NULL");
  if (activity < 0 || activity >= rt->n_act)
    return TPLVM__FAIL(TPLVM__CTX(rt), TPLVM_ERR_INVALID_ACTIVITY, "runtime_start_state: activity");
  if (sequence < 0) {
    memcpy(x, rt->act_mean + (size_t)activity * rt->q, (size_t)rt->q * sizeof(double));
    return TPLVM_OK;
  }
  for (s = 0; s < rt->n_seq; ++s)
    if (rt->seq_act[s] == activity && k++ == sequence) {
      memcpy(x, rt->seq_x0 + (size_t)s * rt->q, (size_t)rt->q * sizeof(double));
      return TPLVM_OK;
    }
  return TPLVM__FAIL(TPLVM__CTX(rt), TPLVM_ERR_INVALID_SEQUENCE, "runtime_start_state");
}

/* ---- stepping ---- */

/* Pose mean at x into pose (data units): k*^T K^-1 Y, O(N D), in scratch scr; the kernel
   row a block of columns at a time, the sum over rows in one order whatever the blocks. */
static void tplvm__rt_pose(const tplvm_runtime *rt, double *scr, const double *x, double *pose) {
  int j0, j, c, n = rt->n, d = rt->d, dp = rt->dp;
  double *TPLVM__RESTRICT acc = tplvm__rt_acc(rt, scr);
#ifdef TPLVM__SIMD_AVX512
  const int vec = d >= 8 && d <= 64, nv = dp / 8; /* the weights stream once, in 8 registers */
  __m512d a0 = _mm512_setzero_pd(), a1 = a0, a2 = a0, a3 = a0, a4 = a0, a5 = a0, a6 = a0, a7 = a0;
#endif
  for (c = 0; c < d; ++c) acc[c] = 0.0;
  for (j0 = 0; j0 < n; j0 += TPLVM__RT_BLOCK) {
    int m = n - j0 < TPLVM__RT_BLOCK ? n - j0 : TPLVM__RT_BLOCK;
    tplvm__krow row;
    const double *ks;
    tplvm__krow_init(&rt->kernel, m, scr, &row);
    row.m = m;
    row.diag = -1;
    tplvm__kernel_row(&rt->kernel, &rt->plan, rt->q, x, 1, rt->xt + j0, (size_t)n, &row);
    ks = tplvm__krow_root(&rt->kernel, &row);
    j = 0;
#ifdef TPLVM__SIMD_AVX512
    if (vec) {
      const double *aj = rt->alpha_p + (size_t)j0 * dp;
      for (; j < m; ++j, aj += dp) {
        __m512d kj = _mm512_set1_pd(ks[j]);
        a0 = _mm512_fmadd_pd(kj, _mm512_load_pd(aj), a0);
        if (nv > 1) a1 = _mm512_fmadd_pd(kj, _mm512_load_pd(aj + 8), a1);
        if (nv > 2) a2 = _mm512_fmadd_pd(kj, _mm512_load_pd(aj + 16), a2);
        if (nv > 3) a3 = _mm512_fmadd_pd(kj, _mm512_load_pd(aj + 24), a3);
        if (nv > 4) a4 = _mm512_fmadd_pd(kj, _mm512_load_pd(aj + 32), a4);
        if (nv > 5) a5 = _mm512_fmadd_pd(kj, _mm512_load_pd(aj + 40), a5);
        if (nv > 6) a6 = _mm512_fmadd_pd(kj, _mm512_load_pd(aj + 48), a6);
        if (nv > 7) a7 = _mm512_fmadd_pd(kj, _mm512_load_pd(aj + 56), a7);
      }
      continue;
    }
#endif
    for (; j + 4 <= m; j += 4) { /* four rows per pass: one load/store of acc per 4 fma */
      const double *TPLVM__RESTRICT r0 = rt->alpha_p + (size_t)(j0 + j) * dp, *r1 = r0 + dp,
                                    *r2 = r1 + dp, *r3 = r2 + dp;
      double k0 = ks[j], k1 = ks[j + 1], k2 = ks[j + 2], k3 = ks[j + 3];
      for (c = 0; c < d; ++c) acc[c] += k0 * r0[c] + k1 * r1[c] + k2 * r2[c] + k3 * r3[c];
    }
    for (; j < m; ++j) {
      const double *TPLVM__RESTRICT aj = rt->alpha_p + (size_t)(j0 + j) * dp;
      for (c = 0; c < d; ++c) acc[c] += ks[j] * aj[c];
    }
  }
#ifdef TPLVM__SIMD_AVX512
  if (vec) {
    _mm512_storeu_pd(acc, a0); /* acc holds dp <= 64 entries */
    if (nv > 1) _mm512_storeu_pd(acc + 8, a1);
    if (nv > 2) _mm512_storeu_pd(acc + 16, a2);
    if (nv > 3) _mm512_storeu_pd(acc + 24, a3);
    if (nv > 4) _mm512_storeu_pd(acc + 32, a4);
    if (nv > 5) _mm512_storeu_pd(acc + 40, a5);
    if (nv > 6) _mm512_storeu_pd(acc + 48, a6);
    if (nv > 7) _mm512_storeu_pd(acc + 56, a7);
  }
#endif
  for (c = 0; c < d; ++c) pose[c] = acc[c] * rt->scale[c] + rt->mean[c];
}

/* x_next and the weights from x: each activity's dynamics mean and subset variance. */
static void tplvm__rt_step(const tplvm_runtime *rt, double *scr, const double *x, double *x_next,
                           double *lw) {
  double mu[TPLVM_MAX_ACTIVITIES * TPLVM_MAX_LATENT];
  int a, q = rt->q, c, j0;
  for (a = 0; a < rt->n_act; ++a) {
    int off = rt->act_off[a], na = rt->act_off[a + 1] - off;
    const tplvm__kplan *plan = &rt->dplan[a];
    const double *za = rt->dat + (size_t)off * q; /* q x n_a */
    double *m = mu + (size_t)a * q, s2;
    for (c = 0; c < q; ++c) m[c] = rt->diff ? x[c] : 0.0;
    for (j0 = 0; j0 < na; j0 += TPLVM__RT_BLOCK) { /* mean: k*^T K_a^-1 Z_a, O(n_a Q) */
      int nb = na - j0 < TPLVM__RT_BLOCK ? na - j0 : TPLVM__RT_BLOCK;
      tplvm__krow row;
      const double *ks;
      tplvm__krow_init(&rt->dkern[a], nb, scr, &row);
      row.m = nb;
      row.diag = -1;
      tplvm__kernel_row(&rt->dkern[a], plan, q, x, 1, rt->dxt + (size_t)off * q + j0, (size_t)na,
                        &row);
      ks = tplvm__krow_root(&rt->dkern[a], &row);
      for (c = 0; c < q; ++c) m[c] += tplvm__dot(nb, ks, za + (size_t)c * na + j0);
    }
    s2 = tplvm__sod_var(&rt->dkern[a], plan, q, x, rt->mix_xt + rt->mix_xo[a], rt->mix_n[a],
                        rt->mix_linv + rt->mix_lo[a], scr);
    lw[a] = -0.5 * q * log(6.283185307179586477 * s2);
  }
  tplvm__normalise_log_weights(rt->n_act, lw);
  for (c = 0; c < q; ++c) {
    double sacc = 0.0;
    for (a = 0; a < rt->n_act; ++a) sacc += lw[a] * mu[(size_t)a * q + c];
    x_next[c] = sacc;
  }
}

/* ---- per-character state ---- */

/* A state's arrays after its header: latent point, weights, pose, two sets of channels, the
   spare pose row, scratch. Counted (st NULL) or laid out from base. */
static size_t tplvm__rts_layout(const tplvm_runtime *rt, tplvm_runtime_state *st, double *base) {
  size_t nch = rt->feat ? (size_t)rt->feat->n_channels : 0u;
  tplvm_runtime_state tmp;
  tplvm__carve c;
  if (!st) st = &tmp;
  c.base = base;
  c.at = 0;
  st->x = tplvm__take(&c, (size_t)rt->q);
  st->w = tplvm__take(&c, (size_t)rt->n_act);
  st->pose = tplvm__take(&c, (size_t)rt->dp);
  st->ch = tplvm__take(&c, nch);
  st->ch_next = tplvm__take(&c, nch);
  st->spare = tplvm__take(&c, (size_t)rt->dp);
  st->scr = tplvm__take(&c, rt->scr);
  return c.at;
}

TPLVM_DEF size_t tplvm_runtime_state_size(const tplvm_runtime *rt) {
  if (!rt) return 0;
  return ((sizeof(tplvm_runtime_state) + 63u) & ~(size_t)63u) + 64u +
         tplvm__rts_layout(rt, NULL, NULL) * sizeof(double);
}

/* Frame 0 of a character at latent point x with its root at root (NULL: the origin): the pose
   there and its channels, checked finite before the state takes them; on failure the state
   keeps its frame (when it had one: with restore). */
static tplvm_result tplvm__rts_begin(const tplvm_runtime *rt, tplvm_runtime_state *st,
                                     const double *x, const tplvm_root_state *root, int restore) {
  tplvm_root_state rs;
  int ok, a;
  memset(&rs, 0, sizeof rs);
  if (root) rs = *root;
  tplvm__rt_pose(rt, st->scr, x, st->pose);
  ok = tplvm__all_finite(st->pose, (size_t)rt->d);
  if (ok && rt->feat) {
    tplvm__feat_decode_frame(rt->feat, 0, st->pose, &rs, st->ch_next, st->ch_next);
    ok = tplvm__all_finite(st->ch_next, (size_t)rt->feat->n_channels) &&
         tplvm__all_finite(rs.position, 3) && tplvm__all_finite(&rs.heading, 1);
  }
  if (!ok) {
    if (restore) tplvm__rt_pose(rt, st->scr, st->x, st->pose);
    return TPLVM_ERR_NOT_FINITE;
  }
  if (rt->feat) {
    double *t = st->ch;
    st->ch = st->ch_next;
    st->ch_next = t;
  }
  if (x != st->x) memcpy(st->x, x, (size_t)rt->q * sizeof(double));
  for (a = 0; a < rt->n_act; ++a) st->w[a] = 1.0 / rt->n_act;
  memcpy(st->root_p, rs.position, sizeof st->root_p);
  st->root_h = rs.heading;
  st->frame = 0;
  return TPLVM_OK;
}

TPLVM_DEF tplvm_result tplvm_runtime_state_init(const tplvm_runtime *rt, void *mem, size_t size,
                                                tplvm_runtime_state **out) {
  tplvm_runtime_state *st;
  tplvm_result r;
  if (!rt || !mem || !out)
    return TPLVM__FAIL(TPLVM__CTX(rt), TPLVM_ERR_NULL_ARGUMENT,
                       "runtime_state_init: rt or mem or out NULL");
  if (size < tplvm_runtime_state_size(rt))
    return TPLVM__FAIL(TPLVM__CTX(rt), TPLVM_ERR_BUFFER_TOO_SMALL,
                       "runtime_state_init: size < tplvm_runtime_state_size(rt)");
  st = (tplvm_runtime_state *)(void *)tplvm__align64(mem);
  memset(st, 0, sizeof *st);
  st->rt = rt;
  tplvm__rts_layout(rt, st, tplvm__align64((unsigned char *)st + sizeof *st));
  memcpy(st->x, rt->act_mean, (size_t)rt->q * sizeof(double)); /* activity 0's mean */
  if ((r = tplvm__rts_begin(rt, st, st->x, NULL, 0)) < 0)
    return TPLVM__FAIL(TPLVM__CTX(rt), r, "runtime_state_init");
  *out = st;
  return TPLVM_OK;
}

TPLVM_DEF tplvm_result tplvm_runtime_state_start(const tplvm_runtime *rt, tplvm_runtime_state *st,
                                                 const tplvm_real *x,
                                                 const tplvm_root_state *root) {
  if (!rt || !st || !x)
    return TPLVM__FAIL(TPLVM__CTX(rt), TPLVM_ERR_NULL_ARGUMENT,
                       "runtime_state_start: rt or st or x NULL");
  if (st->rt != rt)
    return TPLVM__FAIL(&rt->ctx, TPLVM_ERR_STATE_MISMATCH,
                       "runtime_state_start: state of another runtime");
  if (!tplvm__all_finite(x, (size_t)rt->q) ||
      (root && (!tplvm__all_finite(root->position, 3) || !tplvm__all_finite(&root->heading, 1))))
    return TPLVM__FAIL(TPLVM__CTX(rt), TPLVM_ERR_NOT_FINITE,
                       "runtime_state_start: x or root not finite");
  {
    tplvm_result r = tplvm__rts_begin(rt, st, x, root, 1);
    return r < 0 ? TPLVM__FAIL(&rt->ctx, r, "runtime_state_start: the pose at x") : r;
  }
}

TPLVM_DEF tplvm_result tplvm_runtime_advance(const tplvm_runtime *rt, tplvm_runtime_state *st) {
  double xn[TPLVM_MAX_LATENT], w[TPLVM_MAX_ACTIVITIES];
  tplvm_root_state rs;
  int ok;
  if (!rt || !st)
    return TPLVM__FAIL(TPLVM__CTX(rt), TPLVM_ERR_NULL_ARGUMENT, "runtime_advance: rt or st NULL");
  if (st->rt != rt)
    return TPLVM__FAIL(&rt->ctx, TPLVM_ERR_STATE_MISMATCH,
                       "runtime_advance: state of another runtime");
  tplvm__rt_step(rt, st->scr, st->x, xn, w);
  tplvm__rt_pose(rt, st->scr, xn, st->pose);
  ok = tplvm__all_finite(xn, (size_t)rt->q) && tplvm__all_finite(st->pose, (size_t)rt->d);
  memcpy(rs.position, st->root_p, sizeof st->root_p);
  rs.heading = st->root_h;
  if (ok && rt->feat) { /* into the spare channels, the root carried on from this frame */
    tplvm__feat_decode_frame(rt->feat, 1, st->pose, &rs, st->ch_next, st->ch);
    ok = tplvm__all_finite(st->ch_next, (size_t)rt->feat->n_channels) &&
         tplvm__all_finite(rs.position, 3) && tplvm__all_finite(&rs.heading, 1);
  }
  if (!ok) { /* the state stays as it was */
    tplvm__rt_pose(rt, st->scr, st->x, st->pose);
    return TPLVM__FAIL(TPLVM__CTX(rt), TPLVM_ERR_NOT_FINITE, "runtime_advance");
  }
  if (rt->feat) {
    double *t = st->ch;
    st->ch = st->ch_next;
    st->ch_next = t;
    memcpy(st->root_p, rs.position, sizeof st->root_p);
    st->root_h = rs.heading;
  }
  memcpy(st->x, xn, (size_t)rt->q * sizeof(double));
  memcpy(st->w, w, (size_t)rt->n_act * sizeof(double));
  st->frame++;
  return TPLVM_OK;
}

TPLVM_DEF tplvm_result tplvm_runtime_state_frame(const tplvm_runtime *rt,
                                                 const tplvm_runtime_state *st, tplvm_real *x,
                                                 tplvm_real *weights, tplvm_real *features,
                                                 tplvm_real *channels, tplvm_root_state *root) {
  if (!rt || !st)
    return TPLVM__FAIL(TPLVM__CTX(rt), TPLVM_ERR_NULL_ARGUMENT,
                       "runtime_state_frame: rt or st NULL");
  if (st->rt != rt)
    return TPLVM__FAIL(&rt->ctx, TPLVM_ERR_STATE_MISMATCH,
                       "runtime_state_frame: state of another runtime");
  if (channels && !rt->feat)
    return TPLVM__FAIL(TPLVM__CTX(rt), TPLVM_ERR_NO_FEATURES,
                       "runtime_state_frame: channels without a feature mapping");
  if (x) memcpy(x, st->x, (size_t)rt->q * sizeof(double));
  if (weights) memcpy(weights, st->w, (size_t)rt->n_act * sizeof(double));
  if (features) memcpy(features, st->pose, (size_t)rt->d * sizeof(double));
  if (channels) memcpy(channels, st->ch, (size_t)rt->feat->n_channels * sizeof(double));
  if (root) {
    memcpy(root->position, st->root_p, sizeof st->root_p);
    root->heading = st->root_h;
  }
  return TPLVM_OK;
}

TPLVM_DEF tplvm_result tplvm_runtime_state_fk(const tplvm_runtime *rt,
                                              const tplvm_runtime_state *st, tplvm_real *pos,
                                              tplvm_real *rot) {
  if (!rt || !st || !pos || !rot)
    return TPLVM__FAIL(TPLVM__CTX(rt), TPLVM_ERR_NULL_ARGUMENT,
                       "runtime_state_fk: rt or st or pos or rot NULL");
  if (st->rt != rt)
    return TPLVM__FAIL(&rt->ctx, TPLVM_ERR_STATE_MISMATCH,
                       "runtime_state_fk: state of another runtime");
  if (!rt->skel)
    return TPLVM__FAIL(TPLVM__CTX(rt), TPLVM_ERR_NO_SKELETON, "runtime_state_fk: no skeleton");
  tplvm__fk_run(rt->skel, st->ch, pos, rot); /* the skeleton was checked at load */
  return TPLVM_OK;
}

TPLVM_DEF tplvm_result tplvm_runtime_pose(const tplvm_runtime *rt, tplvm_runtime_state *st,
                                          const tplvm_real *x, tplvm_real *pose) {
  if (!rt || !st || !x || !pose)
    return TPLVM__FAIL(TPLVM__CTX(rt), TPLVM_ERR_NULL_ARGUMENT,
                       "runtime_pose: rt or st or x or pose NULL");
  if (st->rt != rt)
    return TPLVM__FAIL(&rt->ctx, TPLVM_ERR_STATE_MISMATCH,
                       "runtime_pose: state of another runtime");
  if (!tplvm__all_finite(x, (size_t)rt->q))
    return TPLVM__FAIL(TPLVM__CTX(rt), TPLVM_ERR_NOT_FINITE, "runtime_pose: x not finite");
  tplvm__rt_pose(rt, st->scr, x, st->spare);
  if (!tplvm__all_finite(st->spare, (size_t)rt->d))
    return TPLVM__FAIL(TPLVM__CTX(rt), TPLVM_ERR_NOT_FINITE, "runtime_pose: st->spare not finite");
  memcpy(pose, st->spare, (size_t)rt->d * sizeof(double));
  return TPLVM_OK;
}

TPLVM_DEF tplvm_result tplvm_runtime_step(const tplvm_runtime *rt, tplvm_runtime_state *st,
                                          const tplvm_real *x, tplvm_real *x_next,
                                          tplvm_real *weights, tplvm_real *pose) {
  double lw[TPLVM_MAX_ACTIVITIES], xn[TPLVM_MAX_LATENT];
  if (!rt || !st || !x || !x_next)
    return TPLVM__FAIL(TPLVM__CTX(rt), TPLVM_ERR_NULL_ARGUMENT,
                       "runtime_step: rt or st or x or x_next NULL");
  if (st->rt != rt)
    return TPLVM__FAIL(&rt->ctx, TPLVM_ERR_STATE_MISMATCH,
                       "runtime_step: state of another runtime");
  if (!tplvm__all_finite(x, (size_t)rt->q))
    return TPLVM__FAIL(TPLVM__CTX(rt), TPLVM_ERR_NOT_FINITE, "runtime_step: x not finite");
  tplvm__rt_step(rt, st->scr, x, xn, lw);
  if (!tplvm__all_finite(xn, (size_t)rt->q))
    return TPLVM__FAIL(TPLVM__CTX(rt), TPLVM_ERR_NOT_FINITE, "runtime_step: xn not finite");
  if (pose) { /* into the spare row first: outputs are written only when all are finite */
    tplvm__rt_pose(rt, st->scr, xn, st->spare);
    if (!tplvm__all_finite(st->spare, (size_t)rt->d))
      return TPLVM__FAIL(TPLVM__CTX(rt), TPLVM_ERR_NOT_FINITE,
                         "runtime_step: st->spare not finite");
    memcpy(pose, st->spare, (size_t)rt->d * sizeof(double));
  }
  memcpy(x_next, xn, (size_t)rt->q * sizeof(double));
  if (weights) memcpy(weights, lw, (size_t)rt->n_act * sizeof(double));
  return TPLVM_OK;
}

#endif /* TPLVM_IMPLEMENTATION_INCLUDED */
#endif /* TPLVM_IMPLEMENTATION */

/*
------------------------------------------------------------------------------
MIT License

Copyright (c) 2026 The tplvm authors

Permission is hereby granted, free of charge, to any person obtaining a copy of
this software and associated documentation files (the "Software"), to deal in
the Software without restriction, including without limitation the rights to
use, copy, modify, merge, publish, distribute, sublicense, and/or sell copies
of the Software, and to permit persons to whom the Software is furnished to do
so, subject to the following conditions:

The above copyright notice and this permission notice shall be included in all
copies or substantial portions of the Software.

THE SOFTWARE IS PROVIDED "AS IS", WITHOUT WARRANTY OF ANY KIND, EXPRESS OR
IMPLIED, INCLUDING BUT NOT LIMITED TO THE WARRANTIES OF MERCHANTABILITY,
FITNESS FOR A PARTICULAR PURPOSE AND NONINFRINGEMENT. IN NO EVENT SHALL THE
AUTHORS OR COPYRIGHT HOLDERS BE LIABLE FOR ANY CLAIM, DAMAGES OR OTHER
LIABILITY, WHETHER IN AN ACTION OF CONTRACT, TORT OR OTHERWISE, ARISING FROM,
OUT OF OR IN CONNECTION WITH THE SOFTWARE OR THE USE OR OTHER DEALINGS IN THE
SOFTWARE.
------------------------------------------------------------------------------
*/
