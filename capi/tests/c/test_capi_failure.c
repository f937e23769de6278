/* The C API's GPU failures from C: built with the system cc and run by capi/tests/capi.rs with one of
 * the test-only hooks set in the environment.
 * usage: test_capi_failure MODEL PIXELS.rgb WIDTH HEIGHT fail|lost
 *   fail (TRAVPRO_TEST_FAIL_SUBMIT=2): the second infer returns TRAVPRO_ERR_INFER naming the
 *        injected failure; the engine stays usable and gives the first frame's maps again.
 *   lost (TRAVPRO_TEST_LOSE_DEVICE=2): the device is destroyed before the second submit; that
 *        and every later call return TRAVPRO_ERR_DEVICE_LOST; freeing the engine still works.
 * Prints "ok" and exits 0 on success. */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include "check.h"

int main(int argc, char **argv) {
    CHECK(argc == 6, "usage: test_capi_failure MODEL PIXELS WIDTH HEIGHT fail|lost");
    uint32_t w = (uint32_t)atoi(argv[3]), h = (uint32_t)atoi(argv[4]);
    unsigned char *rgb = read_rgb(argv[2], w, h);
    int lost = strcmp(argv[5], "lost") == 0;
    CHECK(lost || strcmp(argv[5], "fail") == 0, "mode %s", argv[5]);

    TravproEngine *e = NULL;
    CHECK(travpro_engine_new(argv[1], &e) == TRAVPRO_OK, "engine_new");
    uint32_t gh = 0, gw = 0;
    CHECK(travpro_engine_grid(e, &gh, &gw) == TRAVPRO_OK, "grid");
    size_t cells = (size_t)gh * gw;
    float *pi = malloc(cells * sizeof(float)), *d = malloc(cells * sizeof(float));
    float *pi2 = malloc(cells * sizeof(float)), *d2 = malloc(cells * sizeof(float));

    int rc = travpro_engine_infer(e, rgb, w, h, w * 3, TRAVPRO_FORMAT_RGB8, pi, d, cells, &gh, &gw);
    CHECK(rc == TRAVPRO_OK, "first infer gave %d", rc);
    rc = travpro_engine_infer(e, rgb, w, h, w * 3, TRAVPRO_FORMAT_RGB8, pi2, d2, cells, &gh, &gw);
    if (!lost) {
        CHECK(rc == TRAVPRO_ERR_INFER, "the injected failure gave %d", rc);
        CHECK(strstr(travpro_last_error(), "injected") != NULL, "message names the failure");
        for (int i = 0; i < 2; i++) {
            rc = travpro_engine_infer(e, rgb, w, h, w * 3, TRAVPRO_FORMAT_RGB8, pi2, d2, cells,
                                      &gh, &gw);
            CHECK(rc == TRAVPRO_OK, "infer after the failure gave %d", rc);
            CHECK(memcmp(pi, pi2, cells * sizeof(float)) == 0 &&
                      memcmp(d, d2, cells * sizeof(float)) == 0,
                  "maps after the failure differ");
        }
    } else {
        CHECK(rc == TRAVPRO_ERR_DEVICE_LOST, "the lost device gave %d", rc);
        CHECK(strstr(travpro_last_error(), "device lost") != NULL, "message says device lost");
        rc = travpro_engine_infer(e, rgb, w, h, w * 3, TRAVPRO_FORMAT_RGB8, pi2, d2, cells, &gh, &gw);
        CHECK(rc == TRAVPRO_ERR_DEVICE_LOST, "infer after the loss gave %d", rc);
        int ready = -1;
        rc = travpro_engine_push(e, rgb, w, h, w * 3, TRAVPRO_FORMAT_RGB8, pi2, d2, cells, &ready);
        CHECK(rc == TRAVPRO_ERR_DEVICE_LOST, "push after the loss gave %d", rc);
        rc = travpro_engine_flush(e, pi2, d2, cells, &ready);
        CHECK(rc == TRAVPRO_OK && ready == 0, "flush with nothing in flight gave %d", rc);
    }
    travpro_engine_free(e);
    free(rgb), free(pi), free(d), free(pi2), free(d2);
    printf("ok\n");
    return 0;
}
