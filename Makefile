# clampless: one entry point. `make check` and `make run` install what they need (deps) and build (all).
# Layout: src/*.c, src/*.cpp, src/match/*.cpp and drivers/*.c form libclampless.a; every program, test and
# benchmark links it. tests/test_<module>.c is one cmocka binary a module; tools/<prog>/*.c one program each.

SAN     ?=
BUILD   ?= build$(if $(SAN),-san)
PREFIX  ?= /usr/local
SYSCONFDIR ?= /etc
UNITDIR ?= /etc/systemd/system
# The build steps inside check, bench, run, tsan and fuzz compile in parallel, one job a core.
JOBS    ?= $(shell nproc 2>/dev/null || echo 2)

CC      ?= cc
CXX     ?= c++
PKGS    := opencv4 eigen3 aravis-0.8 libmodbus libsystemd libconfig jansson zlib
TEST_PKGS := cmocka

# Debian packages the build and tests need; `make deps` installs the missing ones once.
DEB_PKGS := build-essential pkg-config libopencv-dev libeigen3-dev libflann-dev liblz4-dev libaravis-dev \
            libusb-1.0-0-dev aravis-tools libmodbus-dev libcmocka-dev libsystemd-dev libconfig-dev \
            libjansson-dev zlib1g-dev mbpoll iproute2 util-linux python3 valgrind libnanoflann-dev
# Only the PCL comparison benchmark needs PCL (a large install), so only `make bench` asks for it. nanoflann
# (headers only, for bench_kdtree: is it 2x FLANN on our work?) is above: `all` builds every benchmark.
DEB_BENCH_PKGS := libpcl-dev

HAVE_ARAVIS := $(shell pkg-config --exists aravis-0.8 2>/dev/null && echo 1)

WARN    := -Wall -Wextra -Werror
SANITIZERS := -fsanitize=address,undefined -fno-omit-frame-pointer -fno-sanitize-recover=undefined
SANFLAGS := $(if $(SAN),$(SANITIZERS))
OPT     ?= -O2 -g
PKG_CFLAGS := $(shell pkg-config --cflags $(PKGS) 2>/dev/null)
PKG_LIBS   := $(shell pkg-config --libs $(PKGS) 2>/dev/null) -llz4
CPPFLAGS += -Iinclude -Isrc -D_GNU_SOURCE -MMD -MP $(if $(HAVE_ARAVIS),-DHAVE_ARAVIS=1)
CFLAGS  += -std=c11 $(OPT) $(WARN) $(SANFLAGS) -pthread
CXXFLAGS += -std=c++17 $(OPT) $(WARN) $(SANFLAGS) -pthread
LDFLAGS += $(SANFLAGS) -pthread
LDLIBS  += $(PKG_LIBS) -lstdc++ -lm

CORE_SRC := $(wildcard src/*.c src/*.cpp src/match/*.cpp drivers/*.c)
CORE_OBJ := $(patsubst %,$(BUILD)/%.o,$(CORE_SRC))
LIB      := $(BUILD)/libclampless.a

PROGS    := $(notdir $(patsubst %/,%,$(dir $(wildcard tools/*/main.c src/clamplessd/main.c))))
PROG_BIN := $(addprefix $(BUILD)/,$(filter-out bench,$(PROGS)))
BENCH_SRC := $(wildcard tools/bench/bench_*.c tools/bench/bench_*.cpp)
BENCH_BIN := $(patsubst tools/bench/%,$(BUILD)/bench/%,$(basename $(filter-out %_pcl.cpp,$(BENCH_SRC))))
TEST_SRC := $(wildcard tests/test_*.c)
TEST_BIN := $(patsubst tests/%.c,$(BUILD)/tests/%,$(TEST_SRC))
TEST_HELPERS := $(patsubst %,$(BUILD)/%.o,$(wildcard tests/support/*.c))
# Kept, not removed as intermediates after a link: a parallel make linking another test still needs them.
.SECONDARY: $(TEST_HELPERS)

.PHONY: all deps deps-bench check bench run demo-extract install clean
all: $(LIB) $(PROG_BIN) $(TEST_BIN) $(BENCH_BIN)

deps:
	@missing=$$(for p in $(DEB_PKGS); do dpkg-query -W -f='$${Status}\n' $$p 2>/dev/null | grep -q '^install ok installed' || echo $$p; done); \
	if [ -z "$$missing" ]; then exit 0; fi; \
	if [ "$$(id -u)" != 0 ]; then echo "missing packages; run as root: apt-get install -y $$missing"; exit 1; fi; \
	echo "installing: $$missing"; \
	apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $$missing

deps-bench: deps
	@missing=$$(for p in $(DEB_BENCH_PKGS); do dpkg-query -W -f='$${Status}\n' $$p 2>/dev/null | grep -q '^install ok installed' || echo $$p; done); \
	if [ -z "$$missing" ]; then exit 0; fi; \
	if [ "$$(id -u)" != 0 ]; then echo "missing packages; run as root: apt-get install -y $$missing"; exit 1; fi; \
	apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $$missing

# V=1 shows the full command lines.
Q := $(if $(V),,@)
$(BUILD)/%.c.o: %.c
	@mkdir -p $(dir $@)
	@$(if $(V),,echo "  CC    $<")
	$(Q)$(CC) $(CPPFLAGS) $(PKG_CFLAGS) $(CFLAGS) -c $< -o $@
$(BUILD)/%.cpp.o: %.cpp
	@mkdir -p $(dir $@)
	@$(if $(V),,echo "  CXX   $<")
	$(Q)$(CXX) $(CPPFLAGS) $(PKG_CFLAGS) $(CXXFLAGS) -c $< -o $@

$(LIB): $(CORE_OBJ)
	@rm -f $@
	@echo "  AR    $@"
	$(Q)ar rcs $@ $^

# A program is every .c/.cpp in its folder; clamplessd lives in src/clamplessd/ (not part of the library).
define prog_rule
$(BUILD)/$(1): $(patsubst %,$(BUILD)/%.o,$(wildcard tools/$(1)/*.c tools/$(1)/*.cpp src/$(1)/*.c)) $(LIB)
	@echo "  LD    $$@"
	$$(Q)$$(CXX) $$(LDFLAGS) $$^ $$(LDLIBS) $$(PROG_LDFLAGS_$(1)) -o $$@
endef
# cellsim bounds the fake camera thread's g_poll (tools/cellsim/camera.c): its own must be the one libaravis finds
PROG_LDFLAGS_cellsim := -Wl,--export-dynamic-symbol=g_poll
$(foreach p,$(filter-out bench,$(PROGS)),$(eval $(call prog_rule,$(p))))

$(BUILD)/bench/%: $(BUILD)/tools/bench/%.c.o $(LIB)
	@mkdir -p $(dir $@)
	@echo "  LD    $@"
	$(Q)$(CXX) $(LDFLAGS) $^ $(LDLIBS) -o $@
$(BUILD)/bench/%: $(BUILD)/tools/bench/%.cpp.o $(LIB)
	@mkdir -p $(dir $@)
	@echo "  LD    $@"
	$(Q)$(CXX) $(LDFLAGS) $^ $(LDLIBS) -o $@

# test_camera_v4l2 counts allocations on the acquisition path.
TEST_LDFLAGS_test_camera_v4l2 := -Wl,--wrap=malloc -Wl,--wrap=calloc -Wl,--wrap=realloc
# test_triangulate, test_ringbuf and test_posesync count allocations on the acquisition path.
WRAP_ALLOC := -Wl,--wrap=malloc -Wl,--wrap=calloc -Wl,--wrap=realloc -Wl,--wrap=aligned_alloc
TEST_LDFLAGS_test_triangulate := $(WRAP_ALLOC)
TEST_LDFLAGS_test_ringbuf := $(WRAP_ALLOC)
TEST_LDFLAGS_test_posesync := $(WRAP_ALLOC)
$(BUILD)/tests/%: $(BUILD)/tests/%.c.o $(TEST_HELPERS) $(LIB)
	@mkdir -p $(dir $@)
	@echo "  LD    $@"
	$(Q)$(CXX) $(LDFLAGS) $^ $(LDLIBS) $(shell pkg-config --libs $(TEST_PKGS) 2>/dev/null) $(TEST_LDFLAGS_$*) -o $@

# Every test binary runs even when one fails; the summary line counts them and the exit status says.
# Under the sanitizers the benchmarks are not built (the plain build compiles them warning-free, make bench runs
# them; building them under ASan took 74 s of CI's 15 minutes).
check: deps
	@$(MAKE) --no-print-directory -j$(JOBS) $(if $(SAN),$(LIB) $(PROG_BIN) $(TEST_BIN),all)
	@pass=0; fail=0; failed=""; \
	for t in $(TEST_BIN); do \
	  echo "== $$t"; \
	  if CL_BUILD=$(BUILD) $$t; then pass=$$((pass+1)); else fail=$$((fail+1)); failed="$$failed $$t"; fi; \
	done; \
	echo "tests: $$pass passed, $$fail failed"; \
	[ -z "$$failed" ] || { echo "failed:$$failed"; exit 1; }

# Benchmarks build apart (build-bench/, -O3 -march=native) so they never mix objects with the test build.
bench: deps-bench
	@$(MAKE) --no-print-directory -j$(JOBS) all BUILD=build-bench OPT="-O3 -march=native -g"
	@for b in $(patsubst $(BUILD)/%,build-bench/%,$(BENCH_BIN)); do echo "== $$b"; CL_BUILD=build-bench $$b || exit 1; done

# The matcher benchmarks' shared synthetic pallets (tools/mkscenes, docs/models.md), and the PCL baseline
# (tools/bench/bench_match_pcl.cpp): PCL only here, its one heavy file compiled once at -O2 with PCL's flags.
# Both run before the benchmarks above; the baseline leaves build-bench/scenes/pcl_result.json for bench_match.
# (-Wno-array-bounds: GCC 12 misreads Eigen's SSE loads in umeyama, instantiated by PCL's registration headers.)
PCL_PKGS := pcl_common pcl_features pcl_filters pcl_kdtree pcl_registration pcl_sample_consensus pcl_search \
            pcl_segmentation
BENCH_MAKE := $(MAKE) --no-print-directory -j$(JOBS) BUILD=build-bench OPT="-O3 -march=native -g"
.PHONY: bench-scenes bench-pcl
bench: bench-pcl
bench-scenes: deps-bench
	@$(BENCH_MAKE) build-bench/mkscenes
	@build-bench/mkscenes --out build-bench/scenes > build-bench/mkscenes.log || { cat build-bench/mkscenes.log; exit 1; }
	@tail -n 1 build-bench/mkscenes.log
build-bench/pcl/bench_match_pcl.o: tools/bench/bench_match_pcl.cpp include/clampless/mesh.h include/clampless/sample.h
	@mkdir -p $(dir $@)
	@echo "  CXX   $< (PCL, -O2, a minute or two)"
	$(Q)$(CXX) -std=c++17 -O2 -g $(WARN) -Wno-array-bounds -pthread -fopenmp -Iinclude \
	  $(patsubst -I%,-isystem %,$(shell pkg-config --cflags $(PCL_PKGS) eigen3 jansson 2>/dev/null)) -c $< -o $@
build-bench/bench/bench_match_pcl: build-bench/pcl/bench_match_pcl.o build-bench/libclampless.a
	@mkdir -p $(dir $@)
	@echo "  LD    $@"
	$(Q)$(CXX) -pthread -fopenmp $^ $(PKG_LIBS) $(shell pkg-config --libs $(PCL_PKGS) 2>/dev/null) -lstdc++ -lm -o $@
bench-pcl: bench-scenes
	@$(BENCH_MAKE) build-bench/bench/bench_match_pcl
	@echo "== build-bench/bench/bench_match_pcl"; CL_BUILD=build-bench OMP_WAIT_POLICY=passive build-bench/bench/bench_match_pcl
# The PCL half of Fig. 6 (voxel x iterations, 12 runs): slow, so only on request; bench_match plots it when present.
.PHONY: bench-pcl-sweep
bench-pcl-sweep: bench-scenes
	@$(BENCH_MAKE) build-bench/bench/bench_match_pcl
	@CL_BUILD=build-bench OMP_WAIT_POLICY=passive build-bench/bench/bench_match_pcl --sweep

run: deps
	@$(MAKE) --no-print-directory -j$(JOBS) all
	@tools/run.sh $(BUILD)

# The laser-line extractor alone, on a synthetic frame with known truth.
demo-extract: deps
	@$(MAKE) --no-print-directory -j$(JOBS) all
	@tools/demo_extract.sh $(BUILD)

install: all
	install -d $(DESTDIR)$(PREFIX)/bin $(DESTDIR)$(SYSCONFDIR)/clampless $(DESTDIR)$(UNITDIR)
	install -m 0755 $(PROG_BIN) $(DESTDIR)$(PREFIX)/bin/
	cp -r config/. $(DESTDIR)$(SYSCONFDIR)/clampless/
	[ ! -f config/clampless.service ] || install -m 0644 config/clampless.service $(DESTDIR)$(UNITDIR)/

# ThreadSanitizer on the lock-free modules (ring buffer, pose history), built apart in build-tsan/. The tests link
# only the objects they use, so that the rest of the tree need not build under TSan.
TSAN_TESTS := test_ringbuf test_posesync
TSAN_OBJ := $(patsubst %,build-tsan/%.o,src/ringbuf.c src/posesync.c src/pose.c src/error.c src/config.c src/log.c)
.PHONY: tsan
tsan: deps
	@$(MAKE) --no-print-directory -j$(JOBS) BUILD=build-tsan SAN=1 SANITIZERS="-fsanitize=thread -fno-omit-frame-pointer" \
	  $(TSAN_OBJ) $(patsubst %,build-tsan/tests/%.c.o,$(TSAN_TESTS))
	@for t in $(TSAN_TESTS); do echo "  LD    build-tsan/tests/$$t"; \
	  $(CXX) -fsanitize=thread -pthread build-tsan/tests/$$t.c.o $(TSAN_OBJ) $(LDLIBS) \
	    $(shell pkg-config --libs $(TEST_PKGS) 2>/dev/null) $(WRAP_ALLOC) -o build-tsan/tests/$$t || exit 1; done
	@for t in $(TSAN_TESTS); do echo "== build-tsan/tests/$$t"; \
	  CL_RINGBUF_ITEMS=2000000 TSAN_OPTIONS="halt_on_error=1" build-tsan/tests/$$t || exit 1; done

# libFuzzer (tests/fuzz/fuzz_<input>.c, one target an outside input), built apart in build-fuzz/ with clang and
# ASan+UBSan; each runs FUZZ_SECONDS on a copy of its seed corpus (tests/fuzz/corpus/<input>/) and `make fuzz`
# fails on a crash, a leak, a timeout or a sanitizer report (the input is left in build-fuzz/crashes/).
# FUZZ=config runs one target only.
DEB_FUZZ_PKGS := clang-14 libclang-rt-14-dev
FUZZ_SECONDS ?= 60
FUZZ_SRC := $(wildcard tests/fuzz/fuzz_*.c)
FUZZ_NAMES := $(if $(FUZZ),$(FUZZ),$(patsubst tests/fuzz/fuzz_%.c,%,$(FUZZ_SRC)))
FUZZ_SAN := -fsanitize=address,undefined -fno-omit-frame-pointer -fno-sanitize-recover=undefined
FUZZ_MAKE := $(MAKE) --no-print-directory -j$(JOBS) BUILD=build-fuzz CC=clang-14 CXX=clang++-14 SAN=1 \
	SANITIZERS="$(FUZZ_SAN) -fsanitize=fuzzer-no-link"
.PHONY: deps-fuzz fuzz-build fuzz
deps-fuzz: deps
	@missing=$$(for p in $(DEB_FUZZ_PKGS); do dpkg-query -W -f='$${Status}\n' $$p 2>/dev/null | grep -q '^install ok installed' || echo $$p; done); \
	if [ -z "$$missing" ]; then exit 0; fi; \
	if [ "$$(id -u)" != 0 ]; then echo "missing packages; run as root: apt-get install -y $$missing"; exit 1; fi; \
	apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $$missing
fuzz-build: deps-fuzz
	@$(FUZZ_MAKE) build-fuzz/libclampless.a $(patsubst %,build-fuzz/tests/fuzz/fuzz_%.c.o,$(FUZZ_NAMES))
	@for t in $(FUZZ_NAMES); do \
	  if [ ! -e build-fuzz/fuzz_$$t ] || [ build-fuzz/tests/fuzz/fuzz_$$t.c.o -nt build-fuzz/fuzz_$$t ] || \
	     [ build-fuzz/libclampless.a -nt build-fuzz/fuzz_$$t ]; then echo "  LD    build-fuzz/fuzz_$$t"; \
	    clang++-14 $(FUZZ_SAN) -fsanitize=fuzzer -pthread build-fuzz/tests/fuzz/fuzz_$$t.c.o build-fuzz/libclampless.a \
	      $(LDLIBS) -o build-fuzz/fuzz_$$t || exit 1; fi; done
fuzz: fuzz-build
	@fail=""; for t in $(FUZZ_NAMES); do \
	  mkdir -p build-fuzz/corpus/$$t build-fuzz/crashes; \
	  echo "== fuzz_$$t: $(FUZZ_SECONDS) s"; start=$$(date +%s); \
	  LSAN_OPTIONS=suppressions=tests/fuzz/lsan.supp ASAN_OPTIONS=detect_leaks=1:allocator_may_return_null=1 UBSAN_OPTIONS=print_stacktrace=1:halt_on_error=1 \
	  build-fuzz/fuzz_$$t build-fuzz/corpus/$$t tests/fuzz/corpus/$$t -max_total_time=$(FUZZ_SECONDS) \
	    -timeout=10 -rss_limit_mb=2048 -malloc_limit_mb=1024 -max_len=65536 -print_final_stats=1 \
	    -artifact_prefix=build-fuzz/crashes/$$t- > build-fuzz/fuzz_$$t.log 2>&1; rc=$$?; \
	  grep -E '^stat::number_of_executed_units|^#[0-9]+.*DONE' build-fuzz/fuzz_$$t.log | tail -n 2 | sed 's/^/   /'; \
	  echo "bench: fuzz_$${t}_seconds $$(( $$(date +%s) - start )) s"; \
	  if [ $$rc -ne 0 ]; then fail="$$fail $$t"; grep -E 'ERROR|SUMMARY|runtime error|Test unit written' \
	    build-fuzz/fuzz_$$t.log | head -n 8 | sed 's/^/   /'; fi; done; \
	[ -z "$$fail" ] || { echo "fuzz: failed:$$fail (logs build-fuzz/fuzz_*.log, inputs build-fuzz/crashes/)"; exit 1; }

# The soak (tools/soak.sh): clamplessd on cellsim for SOAK_CYCLES fast cycles under random faults, the daemon
# killed and restarted; a bench-style report, fails when a must-be-zero figure is not. Not part of `make check`.
# `make valgrind`: one full cycle of clamplessd under memcheck (same script).
SOAK_CYCLES ?= 200
.PHONY: soak valgrind
soak: deps
	@$(MAKE) --no-print-directory -j$(JOBS) $(BUILD)/cellsim $(BUILD)/clamplessd
	@SOAK_CYCLES=$(SOAK_CYCLES) tools/soak.sh $(BUILD)
valgrind: deps
	@$(MAKE) --no-print-directory -j$(JOBS) $(BUILD)/cellsim $(BUILD)/clamplessd
	@tools/soak.sh --valgrind $(BUILD)

clean:
	rm -rf build build-san build-bench build-tsan

-include $(CORE_OBJ:.o=.d) $(wildcard $(BUILD)/tests/*.d $(BUILD)/tests/fuzz/*.d $(BUILD)/tools/*/*.d $(BUILD)/src/*/*.d)
