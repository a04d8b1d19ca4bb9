// Prints the CUDA kernels' window rule (csrc/na2d/window.h) for the axes read from stdin, one
// "length kernel stride" per line, so that test_cuda_window_rule.py compares it with the torch reference.
//
// Per axis: "axis L K S", then per position i "pos i leader window_start first_query last_query", then per
// tile "tile first last key_first key_count query_first query_count", then "bounds max_key max_query".
#include <cstdio>

#include "na2d/window.h"

using namespace surge::na2d;

int main() {
  int length, kernel, stride;
  while (std::scanf("%d %d %d", &length, &kernel, &stride) == 3) {
    std::printf("axis %d %d %d\n", length, kernel, stride);
    for (int i = 0; i < length; ++i)
      std::printf("pos %d %d %d %d %d\n", i, leader(i, length, stride), window_start(i, length, kernel, stride),
                  first_query(i, length, kernel, stride), last_query(i, length, kernel, stride));
    for (int first = 0; first < length; first += kTile) {
      const int last = imin(first + kTile - 1, length - 1);
      const Span keys = key_range(first, last, length, kernel, stride);
      const Span queries = query_range(first, last, length, kernel, stride);
      std::printf("tile %d %d %d %d %d %d\n", first, last, keys.first, keys.count, queries.first, queries.count);
    }
    std::printf("bounds %d %d\n", max_key_count(kernel, stride), max_query_count(kernel, stride, length));
  }
  return 0;
}
