// The C++ guard of torch 2.14.1's include/ATen/ATen.h (lines 4-6), as shipped.
#if !defined(_MSC_VER) && __cplusplus < 202002L
#error C++20 or later compatible compiler is required to use ATen.
#endif
