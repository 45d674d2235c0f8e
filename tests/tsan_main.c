/* The runtime group alone, for make tsan: many characters stepped from several threads on
   one runtime model, under ThreadSanitizer. */
#include "common.h"

int main(void) { return tplvm_test_runtime() ? 1 : 0; }
