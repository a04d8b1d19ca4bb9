// The C++ guard of torch 2.13.0's include/ATen/ATen.h (lines 4-6), as shipped.
#if !defined(_MSC_VER) && __cplusplus < 201703L
#error C++17 or later compatible compiler is required to use ATen.
#endif
