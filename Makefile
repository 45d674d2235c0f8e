# tplvm: header-only library. Targets:
#   make demo            the README's main example: the topology models of the paper's Fig. 2
#                        on procedural walks and runs, walks animated from foot contacts and
#                        trajectories (Figs. 5-6) written as BVH, then a GPDM on a skeleton's
#                        features saved as a runtime model, and a crowd stepped on that file
#                        alone (engine_crowd: characters written as BVH); $(OUT)/index.html
#                        shows every figure with its caption and the measures printed
#   make demo-topology   the Fig. 2 part alone (demo-topology-cmu: on CMU subject 35, the
#                        hybrid on the CMU BVH walks and runs, from
#                        $(DATA));  make demo-animate: the animation part alone
#                        (demo-animate-cmu: trained on CMU walks and a jump from $(DATA))
#   make demo-gpdm       the GPDM part alone (demo-gpdm-cmu: on CMU subject 35)
#   make demo-gplvm      the 2-D GP-LVM example (make demo-oil: on the oil-flow data)
#   make demo-scale      a sparse (FITC) GPDM on 20,000 procedural frames against the exact
#                        GPDM on a 2,000-frame subsample, then both on CMU subject 35 from
#                        $(DATA) when it is there (about 8 min; SCALE_ARGS="--iters 50"
#                        for a quick run); not part of make demo or make test
#   make test            cmocka suite, built-in linear algebra and OpenBLAS legs (installs
#                        libcmocka-dev and libopenblas-dev through apt-get when missing)
#                        and, when chromium is installed, make check-report
#   make check-report    the report page (index.html, as make demo writes it into $(OUT)) from
#                        short runs of the figure programs, loaded in headless Chromium: every
#                        image must load (tests/check_report.sh)
#   make compile-matrix  C99/C11/C++11 with gcc and clang, -Werror, static TUs, link check
#   make check-blender   Blender's importer on the BVH we write ($(OUT), CMU ASF/AMC), vs tplvm_fk
#   make sanitize        the suite under ASan+UBSan;   make valgrind: under memcheck
#   make tsan            the runtime tests (threads stepping characters on one model) and the
#                        parallel tests (products split across the pthreads pool) under TSan
#   make bench           linear-algebra and objective timings, built-in vs OpenBLAS
#   make fuzz-bvh, fuzz-asf, fuzz-runtime, fuzz-model   libFuzzer + ASan on the loaders
#                        (FUZZ_SECONDS=60); make fuzz-all: all four in turn, logs in build/;
#                        corpora are seeded from $(DATA)/cmu when present
#   make examples        build every example
# Each example compiles the whole of tplvm.h at $(OPT), 10-15 s of one core apiece (a CC line
# says so before each; V=1 shows the compiler commands): the first `make demo` compiles four,
# about a minute, down to half with `make -j2 demo` when two cores are free (the programs then
# run one after another, about 10 s).
CC      ?= cc
CXX     ?= c++
OPT     ?= -O3 -march=native
WARN    := -Wall -Wextra -pedantic
CFLAGS  ?= $(OPT)
DATA    ?= ../shared/data
BUILD   := build
OUT     ?= out
BLAS_LIBS := -lopenblas
# The OpenBLAS leg lowers the order from which TPLVM_BACKEND_DEFAULT uses OpenBLAS (4000 in the
# header) so that its models and calls, all smaller, exercise both sides of the size rule.
BLAS_TEST_MIN_N := -DTPLVM_OPENBLAS_MIN_N=64

TEST_SRC := $(wildcard tests/test_*.c) tests/main.c tests/impl.c
EXAMPLES := $(patsubst examples/%.c,$(BUILD)/%,$(wildcard examples/*.c))

.PHONY: all test test-builtin test-openblas deps deps-openblas compile-matrix sanitize valgrind \
        bench examples demo demo-programs demo-topology demo-topology-cmu demo-animate demo-animate-cmu demo-gpdm demo-gpdm-cmu \
        demo-gplvm demo-oil demo-scale check-report check-report-optional fuzz-bvh fuzz-asf fuzz-runtime fuzz-model fuzz-all check-blender tsan clean

all: examples

$(BUILD):
	@mkdir -p $(BUILD)

deps:
	@sh tests/setup.sh cmocka
	@sh tests/setup.sh locale || echo "tplvm: no de_DE locale could be installed: the locale test will say it skipped"

deps-openblas:
	@sh tests/setup.sh openblas

# ---- tests -------------------------------------------------------------------------------
$(BUILD)/tests-builtin: $(TEST_SRC) tests/common.h tests/ref.h tests/gait_motion.h tplvm.h examples/plot.h | $(BUILD)
	$(CC) -std=c99 $(WARN) $(CFLAGS) -I. $(TEST_SRC) -o $@ -lcmocka -lm -pthread

$(BUILD)/tests-openblas: $(TEST_SRC) tests/common.h tests/ref.h tests/gait_motion.h tplvm.h examples/plot.h | $(BUILD)
	$(CC) -std=c99 $(WARN) $(CFLAGS) -DTPLVM_USE_OPENBLAS $(BLAS_TEST_MIN_N) -I. $(TEST_SRC) -o $@ -lcmocka $(BLAS_LIBS) -lm -pthread

test-builtin: deps $(BUILD)/tests-builtin
	@echo "== test leg: built-in linear algebra =="
	TPLVM_DATA=$(DATA) ./$(BUILD)/tests-builtin

test-openblas: deps deps-openblas $(BUILD)/tests-openblas
	@echo "== test leg: TPLVM_USE_OPENBLAS =="
	TPLVM_DATA=$(DATA) OPENBLAS_NUM_THREADS=1 ./$(BUILD)/tests-openblas

test: test-builtin test-openblas check-report-optional

sanitize: deps deps-openblas | $(BUILD)
	$(CC) -std=c99 $(WARN) -O1 -g -fsanitize=address,undefined -fno-sanitize-recover=all \
	  -I. $(TEST_SRC) -o $(BUILD)/tests-asan -lcmocka -lm -pthread
	TPLVM_DATA=$(DATA) TPLVM_QUICK=1 ./$(BUILD)/tests-asan
	$(CC) -std=c99 $(WARN) -O1 -g -fsanitize=address,undefined -fno-sanitize-recover=all \
	  -DTPLVM_USE_OPENBLAS $(BLAS_TEST_MIN_N) -I. $(TEST_SRC) -o $(BUILD)/tests-asan-blas -lcmocka $(BLAS_LIBS) -lm -pthread
	TPLVM_DATA=$(DATA) TPLVM_QUICK=1 OPENBLAS_NUM_THREADS=1 ./$(BUILD)/tests-asan-blas

tsan: deps | $(BUILD)
	@sh tests/setup.sh fuzzer
	clang -std=c99 $(WARN) -O1 -g -fsanitize=thread -I. -Itests tests/test_runtime.c tests/test_parallel.c tests/tsan_main.c \
	  tests/impl.c -o $(BUILD)/tests-tsan -lcmocka -lm -pthread
	TPLVM_DATA=$(DATA) TSAN_OPTIONS=halt_on_error=1 ./$(BUILD)/tests-tsan

valgrind: deps | $(BUILD)
	$(CC) -std=c99 $(WARN) -O1 -g -I. $(TEST_SRC) -o $(BUILD)/tests-vg -lcmocka -lm -pthread
	TPLVM_DATA=$(DATA) TPLVM_QUICK=1 valgrind --error-exitcode=1 --leak-check=full \
	  --errors-for-leak-kinds=definite,indirect ./$(BUILD)/tests-vg

# ---- compile matrix ----------------------------------------------------------------------
compile-matrix: deps-openblas | $(BUILD)
	@sh tests/compile_matrix.sh

check-blender: $(if $(wildcard $(OUT)/*.bvh),,demo)
	DATA=$(DATA) OUT=$(OUT) sh tests/blender/check_blender.sh

# ---- examples, demo, bench ---------------------------------------------------------------
# V=1: print the compiler commands instead of the CC lines (errors show either way)
V ?=
EX_Q := $(if $(V),,@)
# the CC line: what is compiled and roughly how long (measured: 10-15 s each at -O3
# -march=native on one core of a busy 2-core machine; under a second without tplvm.h)
ex_what = $(if $(shell grep -l TPLVM_IMPLEMENTATION $< 2>/dev/null),$< with the whole of \
  tplvm.h at $(CFLAGS) (10-15 s),$< (a second))

$(BUILD)/%: examples/%.c tplvm.h examples/gait.h examples/report.h examples/plot.h | $(BUILD)
	@$(if $(V),:,echo "CC $@: $(ex_what)")
	$(EX_Q)$(CC) -std=c99 $(WARN) $(CFLAGS) -I. -Iexamples $< -o $@ -lm

examples: $(EXAMPLES)

# The four programs compile first (in parallel under -j; one line first says which are out of
# date), then run one after another: engine_crowd loads the runtime gpdm_walk_run writes, and
# their outputs in $(OUT) have distinct names.
DEMO_BINS := $(BUILD)/topology_fig2 $(BUILD)/animate_walk $(BUILD)/gpdm_walk_run $(BUILD)/engine_crowd

demo-programs: $(DEMO_BINS) $(BUILD)/report_page
	@:

demo_par = $(if $(filter -j%,$(MAKEFLAGS)),,; make -j2 demo compiles two at once)
demo:
	@todo=; for b in $(DEMO_BINS); do $(MAKE) -s -q $$b 2>/dev/null || todo="$$todo $${b##*/}"; done; \
	  set -- $$todo; [ $$# -eq 0 ] || echo "demo: compiling $$# programs ($${todo# }), each with" \
	    "the whole of tplvm.h at $(CFLAGS), 10-15 s apiece$(demo_par); then they run, about 10 s"
	@$(MAKE) --no-print-directory demo-programs
	./$(BUILD)/topology_fig2 --out $(OUT)
	./$(BUILD)/animate_walk --out $(OUT)
	./$(BUILD)/gpdm_walk_run --out $(OUT)
	./$(BUILD)/engine_crowd --out $(OUT)
	./$(BUILD)/report_page --out $(OUT)

demo-topology: $(BUILD)/topology_fig2
	./$(BUILD)/topology_fig2 --out $(OUT)

demo-topology-cmu: $(BUILD)/topology_fig2 $(BUILD)/report_page
	./$(BUILD)/topology_fig2 --cmu $(DATA) --out $(OUT)
	./$(BUILD)/report_page --out $(OUT)

demo-animate: $(BUILD)/animate_walk
	./$(BUILD)/animate_walk --out $(OUT)

demo-animate-cmu: $(BUILD)/animate_walk $(BUILD)/report_page
	./$(BUILD)/animate_walk --cmu $(DATA) --out $(OUT)
	./$(BUILD)/report_page --out $(OUT)

demo-gpdm: $(BUILD)/gpdm_walk_run
	./$(BUILD)/gpdm_walk_run --out $(OUT)

demo-gpdm-cmu: $(BUILD)/gpdm_walk_run $(BUILD)/report_page
	./$(BUILD)/gpdm_walk_run --cmu $(DATA) --out $(OUT)
	./$(BUILD)/report_page --out $(OUT)

demo-gplvm: $(BUILD)/gplvm_fit
	./$(BUILD)/gplvm_fit --out $(OUT)

demo-oil: $(BUILD)/gplvm_fit
	./$(BUILD)/gplvm_fit --oil --n 1000 --out $(OUT) --data $(DATA)

# scale_demo runs its fits on a two-thread pool (TPLVM_PTHREADS): -pthread. Its measures go
# to $(OUT)/scale_demo.measures.tsv, and the report page is rewritten with them beside those
# of the other examples found in $(OUT).
SCALE_ARGS ?=
REPORT_NAMES := topology_fig2 gpdm_walk_run animate_walk topology_fig2_cmu gpdm_walk_run_cmu \
  animate_walk_cmu scale_demo

$(BUILD)/scale_demo: examples/scale_demo.c tplvm.h examples/gait.h examples/report.h | $(BUILD)
	@$(if $(V),:,echo "CC $@: $(ex_what)")
	$(EX_Q)$(CC) -std=c99 $(WARN) $(CFLAGS) -I. -Iexamples $< -o $@ -lm -pthread

demo-scale: $(BUILD)/scale_demo $(BUILD)/report_page
	./$(BUILD)/scale_demo --out $(OUT) --data $(DATA) $(SCALE_ARGS)
	./$(BUILD)/report_page --out $(OUT) $(REPORT_NAMES)

# ---- the report page in headless Chromium ------------------------------------------------
# The three figure programs at REPORT_OPT (the fits are not under test here: they run with
# --iters 30, into build/report-out), the page assembled, loaded from file:// in Chromium,
# every image checked and a screenshot taken (tests/check_report.sh). Part of make test when
# chromium is installed (sh tests/setup.sh chromium), skipped with a message when not.
# -O1 -march=native: a few seconds to compile each, and animate_walk runs in seconds (without
# -march=native, 30). No $(WARN) here: at -O1 gcc's -Wmaybe-uninitialized flags a variable of
# tplvm.h that it does not at -O3; make examples builds the examples with the warnings.
REPORT_OPT ?= -O1 -march=native
REPORT_BIN := $(BUILD)/report
REPORT_PROGS := $(addprefix $(REPORT_BIN)/,topology_fig2 gpdm_walk_run animate_walk report_page)

# the compiler and flags they were built with: another REPORT_OPT or CC rebuilds them
$(REPORT_BIN)/flags: FORCE
	@mkdir -p $(REPORT_BIN)
	@echo '$(CC) $(REPORT_OPT)' | cmp -s - $@ 2>/dev/null || echo '$(CC) $(REPORT_OPT)' > $@

FORCE:

$(REPORT_BIN)/%: examples/%.c tplvm.h examples/gait.h examples/report.h examples/plot.h $(REPORT_BIN)/flags
	@$(if $(V),:,echo "CC $@: $< at $(REPORT_OPT), for the report check")
	$(EX_Q)$(CC) -std=c99 $(REPORT_OPT) -I. -Iexamples $< -o $@ -lm

check-report: $(REPORT_PROGS)
	sh tests/check_report.sh $(REPORT_BIN) $(BUILD)/report-out

check-report-optional:
	@if command -v chromium >/dev/null 2>&1 || command -v chromium-browser >/dev/null 2>&1; then \
	  $(MAKE) --no-print-directory check-report; \
	else echo "check-report: skipped (no chromium; sh tests/setup.sh chromium installs it)"; fi

$(BUILD)/bench: bench/bench.c tplvm.h | $(BUILD)
	$(CC) -std=c99 $(WARN) -O3 -march=native -DTPLVM_USE_OPENBLAS -I. $< -o $@ $(BLAS_LIBS) -lm -pthread

bench: deps-openblas $(BUILD)/bench
	./$(BUILD)/bench

FUZZ_SECONDS ?= 60
FUZZ_FLAGS := -std=c99 -g -O1 -fsanitize=fuzzer,address,undefined -I.

$(BUILD)/fuzz-%: tests/fuzz_%.c tests/fuzz_motion.h tplvm.h | $(BUILD)
	@sh tests/setup.sh fuzzer
	clang $(FUZZ_FLAGS) $< -o $@ -lm

fuzz-bvh: $(BUILD)/fuzz-bvh
	@mkdir -p $(BUILD)/corpus-bvh
	@if [ -d $(DATA)/cmu/bvh ]; then cp $(DATA)/cmu/bvh/*/*.bvh $(BUILD)/corpus-bvh/ 2>/dev/null || true; fi
	./$(BUILD)/fuzz-bvh -max_total_time=$(FUZZ_SECONDS) -max_len=200000 $(BUILD)/corpus-bvh

fuzz-asf: $(BUILD)/fuzz-asf
	@mkdir -p $(BUILD)/corpus-asf
	@if [ -d $(DATA)/cmu/asf-amc ]; then for d in $(DATA)/cmu/asf-amc/*/; do \
	  for m in $$d*.amc; do { cat $$d*.asf; printf '\000'; head -c 30000 $$m; } \
	    > $(BUILD)/corpus-asf/$$(basename $$m .amc); done; done; fi
	./$(BUILD)/fuzz-asf -max_total_time=$(FUZZ_SECONDS) -max_len=200000 $(BUILD)/corpus-asf

fuzz-runtime: $(BUILD)/fuzz-runtime $(BUILD)/gpdm_walk_run
	@mkdir -p $(BUILD)/corpus-runtime
	./$(BUILD)/gpdm_walk_run --out $(BUILD)/corpus-runtime --iters 5 --steps 2 >/dev/null
	./$(BUILD)/fuzz-runtime -max_total_time=$(FUZZ_SECONDS) $(BUILD)/corpus-runtime

fuzz-model: $(BUILD)/fuzz-model $(BUILD)/gpdm_walk_run
	@mkdir -p $(BUILD)/corpus-model
	./$(BUILD)/gpdm_walk_run --out $(BUILD)/corpus-model --iters 5 --steps 2 >/dev/null
	./$(BUILD)/fuzz-model -max_total_time=$(FUZZ_SECONDS) $(BUILD)/corpus-model

# every fuzz target in turn, FUZZ_SECONDS each; a summary line per target at the end
fuzz-all: | $(BUILD)
	@rm -f $(BUILD)/fuzz-all.log
	@for t in bvh asf runtime model; do \
	  $(MAKE) --no-print-directory fuzz-$$t FUZZ_SECONDS=$(FUZZ_SECONDS) > $(BUILD)/fuzz-$$t.log 2>&1; rc=$$?; \
	  echo "fuzz-$$t: exit $$rc, $$(grep -E '^(#[0-9]+.*DONE|Done [0-9]+ runs)' $(BUILD)/fuzz-$$t.log | tr '\n' ' ')" \
	    | tee -a $(BUILD)/fuzz-all.log; \
	  [ $$rc -eq 0 ] || { tail -40 $(BUILD)/fuzz-$$t.log; exit 1; }; \
	done

clean:
	rm -rf $(BUILD) $(OUT)
