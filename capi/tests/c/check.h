/* Shared by the C tests: CHECK(cond, fmt, ...) fails the program with the file, line, condition,
 * message and the API's last error; read_rgb() reads a raw RGB8 frame of w × h pixels. */
#ifndef TRAVPRO_TEST_CHECK_H
#define TRAVPRO_TEST_CHECK_H
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include "travpro.h"

#define CHECK(cond, ...)                                                        \
    do {                                                                        \
        if (!(cond)) {                                                          \
            fprintf(stderr, "FAILED %s:%d: %s: ", __FILE__, __LINE__, #cond);   \
            fprintf(stderr, __VA_ARGS__);                                       \
            fprintf(stderr, " (last error: %s)\n", travpro_last_error());       \
            exit(1);                                                            \
        }                                                                       \
    } while (0)

static inline unsigned char *read_rgb(const char *path, uint32_t w, uint32_t h) {
    size_t n = (size_t)w * h * 3;
    unsigned char *rgb = malloc(n);
    FILE *f = fopen(path, "rb");
    CHECK(rgb && f && fread(rgb, 1, n, f) == n, "reading %s", path);
    fclose(f);
    return rgb;
}
#endif
