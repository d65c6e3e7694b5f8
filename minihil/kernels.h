/* Declarations of minihil/kernels.c (the learner's LayerNorm and Adam loops; see that file). */
#ifndef MINIHIL_KERNELS_H
#define MINIHIL_KERNELS_H

void mh_layer_norm_forward(int R, int D, long lo, long hi, float* x, const float* bias,
                           const float* gamma, const float* beta, float eps, int act, float* xhat,
                           float* rstd, float* z, const float* head_w, float* head_out);
void mh_layer_norm_backward(int R, int D, int e_lo, int e_hi, int act, const float* g,
                            const float* head_g, const float* head_w, float* dhead_w,
                            float* dhead_b, const float* y, const float* xhat, const float* rstd,
                            const float* gamma, float* dx, float* dgamma, float* dbeta,
                            float* dbias);
void mh_tanh_array(long lo, long hi, const float* x, float* y);
void mh_adam_step(long lo, long hi, float* w, const float* g, float* m, float* v, float k1,
                  float k2, double c2, float eps, float neg_lr1, float* target, long n_target,
                  float keep, float tau);
void mh_polyak(long lo, long hi, float* target, const float* source, float keep, float tau);
void mh_crop_decode(int B, int C, int h, int w, long lo, long hi, const unsigned char* codes,
                    long sb, const long long* dy, const long long* dx, const float* scale,
                    float* out);
const char* mh_kernels_source_hash(void);

#endif
