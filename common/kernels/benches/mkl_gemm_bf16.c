// oneMKL's cblas_gemm_bf16bf16f32 at the learner's shapes, one thread: the comparison behind the
// choice of hand-written AMX kernels (README, "Mixed precision"; BENCHMARKS.md). Not built by
// cargo. To run it:
//   python3 -m venv /tmp/mklenv && /tmp/mklenv/bin/pip install mkl-devel
//   gcc -O2 -I/tmp/mklenv/include common/kernels/benches/mkl_gemm_bf16.c -o /tmp/mkl_gemm \
//     -L/tmp/mklenv/lib -l:libmkl_intel_lp64.so.3 -l:libmkl_sequential.so.3 -l:libmkl_core.so.3 -lm
//   LD_LIBRARY_PATH=/tmp/mklenv/lib /tmp/mkl_gemm
// (the .so version suffix is the installed one's: ls /tmp/mklenv/lib).
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include <mkl.h>
static double now(void){struct timespec t;clock_gettime(CLOCK_MONOTONIC,&t);return t.tv_sec+t.tv_nsec*1e-9;}
int main(void){
  int shapes[][3]={{512,256,160},{512,256,256},{512,128,224},{256,256,512},{512,160,256},{32,256,256}};
  for(int s=0;s<6;s++){
    int m=shapes[s][0],n=shapes[s][1],k=shapes[s][2];
    MKL_BF16*a=malloc(2*m*k),*b=malloc(2*k*n); float*c=malloc(4*m*n);
    for(int i=0;i<m*k;i++)a[i]=0x3f80; for(int i=0;i<k*n;i++)b[i]=0x3c00;
    int reps=200; double best=0;
    for(int r=0;r<5;r++){double t0=now();
      for(int i=0;i<reps;i++) cblas_gemm_bf16bf16f32(CblasRowMajor,CblasNoTrans,CblasNoTrans,m,n,k,1.0f,a,k,b,n,0.0f,c,n);
      double g=2.0*m*n*k*reps/(now()-t0)/1e9; if(g>best)best=g;}
    printf("mkl cblas_gemm_bf16bf16f32 %dx%dx%d  %8.0f GFLOP/s\n",m,n,k,best);
  }
  return 0;
}
