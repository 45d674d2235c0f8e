#define TPLVM_IMPLEMENTATION
#define TPLVM_PTHREADS /* the tests use the pthreads pool (test_parallel.c) */
/* split products from 32^3 multiply-adds (3e7 in the header), so that the test sizes of
   test_parallel.c go through the parallel path */
#define TPLVM__PAR_MIN_WORK 32768.0
#include "tplvm.h"
