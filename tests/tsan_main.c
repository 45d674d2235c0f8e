/* The runtime group and the parallel group, for make tsan: many characters stepped from
   several threads on one runtime model, and the linear algebra split across the pthreads
   pool's tasks, under ThreadSanitizer. */
#include "common.h"

int main(void) { return (tplvm_test_runtime() ? 1 : 0) | (tplvm_test_parallel() ? 1 : 0); }
