#include "common.h"

int tplvm_test_membound(void); /* tests/test_membound.c */
int tplvm_test_infer_cmu(void); /* tests/test_infer_cmu.c */
int tplvm_test_numtext(void); /* tests/test_numtext.c */
int tplvm_test_plot(void); /* tests/test_plot.c: examples/plot.h */
int tplvm_test_sparse(void); /* tests/test_sparse.c */
int tplvm_test_ard(void); /* tests/test_ard.c: the RBF_ARD kernel leaf */

int main(void) {
  int failed = 0;
  failed += tplvm_test_linalg();
  failed += tplvm_test_parallel();
  failed += tplvm_test_kernels();
  failed += tplvm_test_ard();
  failed += tplvm_test_optim();
  failed += tplvm_test_gplvm();
  failed += tplvm_test_errors();
  failed += tplvm_test_gpdm();
  failed += tplvm_test_sparse();
  failed += tplvm_test_infer();
  failed += tplvm_test_infer_cmu();
  failed += tplvm_test_runtime();
  failed += tplvm_test_lle();
  failed += tplvm_test_bc();
  failed += tplvm_test_phase();
  failed += tplvm_test_bvh();
  failed += tplvm_test_asf();
  failed += tplvm_test_crosscheck();
  failed += tplvm_test_topology();
  failed += tplvm_test_fk();
  failed += tplvm_test_features();
  failed += tplvm_test_animate();
  failed += tplvm_test_modelfile();
  failed += tplvm_test_membound();
  failed += tplvm_test_numtext();
  failed += tplvm_test_plot();
  printf("tplvm: %d test group failure(s)\n", failed);
  return failed ? 1 : 0;
}
