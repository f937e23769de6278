/* The C API from C: built with the system cc and run by capi/tests/capi.rs.
 * usage: test_capi MODEL PIXELS.rgb WIDTH HEIGHT SITE OUT.bin
 * Scores the RGB8 frame, checks BGR8 / padded RGBA8 copies give the same maps, exercises the
 * errors, switches the site on and off, and writes π, d, π, d′ (grid floats each) to OUT.bin
 * for the Rust side to compare with its own API. Prints "ok" and exits 0 on success. */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include "check.h"

int main(int argc, char **argv) {
    CHECK(argc == 7, "usage: test_capi MODEL PIXELS WIDTH HEIGHT SITE OUT");
    uint32_t w = (uint32_t)atoi(argv[3]), h = (uint32_t)atoi(argv[4]);
    unsigned char *rgb = read_rgb(argv[2], w, h);

    /* errors: a bad model path, a null out pointer */
    TravproEngine *bad = NULL;
    int rc = travpro_engine_new("/nonexistent/model.safetensors", &bad);
    CHECK(rc == TRAVPRO_ERR_MODEL && bad == NULL, "bad path gave %d", rc);
    CHECK(strlen(travpro_last_error()) > 0, "no message for a bad path");
    CHECK(strcmp(travpro_last_error(), travpro_engine_last_error()) == 0, "the two spellings differ");
    CHECK(travpro_engine_new(NULL, NULL) == TRAVPRO_ERR_ARGUMENT, "null out");

    TravproEngine *e = NULL;
    rc = travpro_engine_new(argv[1], &e);
    CHECK(rc == TRAVPRO_OK && e != NULL, "engine_new gave %d", rc);
    CHECK(strlen(travpro_last_error()) == 0, "message after success");
    uint32_t gh = 0, gw = 0;
    CHECK(travpro_engine_grid(e, &gh, &gw) == TRAVPRO_OK && gh * gw > 0, "grid");
    size_t cells = (size_t)gh * gw;
    float *pi = malloc(cells * sizeof(float)), *d = malloc(cells * sizeof(float));
    float *pi2 = malloc(cells * sizeof(float)), *d2 = malloc(cells * sizeof(float));
    float *pis = malloc(cells * sizeof(float)), *ds = malloc(cells * sizeof(float));

    rc = travpro_engine_infer(e, rgb, w, h, w * 3, TRAVPRO_FORMAT_RGB8, pi, d, cells, &gh, &gw);
    CHECK(rc == TRAVPRO_OK, "infer RGB gave %d", rc);

    /* BGR8, tightly packed */
    unsigned char *bgr = malloc((size_t)w * h * 3);
    for (size_t i = 0; i < (size_t)w * h; i++) {
        bgr[3 * i] = rgb[3 * i + 2];
        bgr[3 * i + 1] = rgb[3 * i + 1];
        bgr[3 * i + 2] = rgb[3 * i];
    }
    rc = travpro_engine_infer(e, bgr, w, h, w * 3, TRAVPRO_FORMAT_BGR8, pi2, d2, cells, &gh, &gw);
    CHECK(rc == TRAVPRO_OK, "infer BGR gave %d", rc);
    CHECK(!memcmp(pi, pi2, cells * 4) && !memcmp(d, d2, cells * 4), "BGR differs from RGB");

    /* RGBA8 with 8 bytes of padding per row */
    uint32_t stride = w * 4 + 8;
    unsigned char *rgba = calloc((size_t)stride * h, 1);
    for (uint32_t y = 0; y < h; y++)
        for (uint32_t x = 0; x < w; x++) {
            memcpy(rgba + (size_t)y * stride + 4 * x, rgb + 3 * ((size_t)y * w + x), 3);
            rgba[(size_t)y * stride + 4 * x + 3] = 255;
        }
    rc = travpro_engine_infer(e, rgba, w, h, stride, TRAVPRO_FORMAT_RGBA8, pi2, d2, cells, &gh, &gw);
    CHECK(rc == TRAVPRO_OK, "infer RGBA gave %d", rc);
    CHECK(!memcmp(pi, pi2, cells * 4) && !memcmp(d, d2, cells * 4), "RGBA differs from RGB");

    /* argument errors */
    rc = travpro_engine_infer(e, rgb, w, h, w * 3, 7, pi2, d2, cells, &gh, &gw);
    CHECK(rc == TRAVPRO_ERR_ARGUMENT && strstr(travpro_last_error(), "format"), "format 7: %d", rc);
    rc = travpro_engine_infer(e, rgb, w, h, w * 3 - 1, TRAVPRO_FORMAT_RGB8, pi2, d2, cells, &gh, &gw);
    CHECK(rc == TRAVPRO_ERR_ARGUMENT, "short stride: %d", rc);
    rc = travpro_engine_infer(e, rgb, 4000000000u, 4000000000u, 4000000000u, TRAVPRO_FORMAT_RGB8,
                              pi2, d2, cells, &gh, &gw);
    CHECK(rc == TRAVPRO_ERR_ARGUMENT && strstr(travpro_last_error(), "a side"), "huge: %d", rc);
    rc = travpro_engine_infer(e, rgb, 0, h, w * 3, TRAVPRO_FORMAT_RGB8, pi2, d2, cells, &gh, &gw);
    CHECK(rc == TRAVPRO_ERR_ARGUMENT, "zero width: %d", rc);
    rc = travpro_engine_infer(e, rgb, w, h, w * 3, TRAVPRO_FORMAT_RGB8, pi2, d2, cells - 1, &gh, &gw);
    CHECK(rc == TRAVPRO_ERR_CAPACITY && gh * gw == cells, "capacity: %d", rc);
    rc = travpro_engine_infer(NULL, rgb, w, h, w * 3, TRAVPRO_FORMAT_RGB8, pi2, d2, cells, &gh, &gw);
    CHECK(rc == TRAVPRO_ERR_ARGUMENT, "null handle: %d", rc);
    CHECK(travpro_engine_set_site(e, 3) == TRAVPRO_ERR_SITE, "unloaded site");
    int32_t bad_site = -1;
    CHECK(travpro_engine_load_site(e, "/nonexistent/site.safetensors", &bad_site) == TRAVPRO_ERR_SITE,
          "bad site path");

    /* sites: on gives d′ (π unchanged), off gives d again */
    int32_t site = -1;
    CHECK(travpro_engine_load_site(e, argv[5], &site) == TRAVPRO_OK && site == 0, "load_site");
    CHECK(travpro_engine_set_site(e, site) == TRAVPRO_OK, "set_site");
    rc = travpro_engine_infer(e, rgb, w, h, w * 3, TRAVPRO_FORMAT_RGB8, pis, ds, cells, &gh, &gw);
    CHECK(rc == TRAVPRO_OK, "infer with site gave %d", rc);
    CHECK(!memcmp(pi, pis, cells * 4) && memcmp(d, ds, cells * 4), "site did not change d only");
    CHECK(travpro_engine_set_site(e, -1) == TRAVPRO_OK, "set_site(-1)");
    rc = travpro_engine_infer(e, rgb, w, h, w * 3, TRAVPRO_FORMAT_RGB8, pi2, d2, cells, &gh, &gw);
    CHECK(rc == TRAVPRO_OK && !memcmp(d, d2, cells * 4), "site off is not d");

    /* streaming: each push returns the previous frame's maps; flush returns the last */
    int ready = -1;
    rc = travpro_engine_push(e, rgb, w, h, w * 3, TRAVPRO_FORMAT_RGB8, pi2, d2, cells, &ready);
    CHECK(rc == TRAVPRO_OK && ready == 0, "first push: %d, ready %d", rc, ready);
    for (int k = 0; k < 3; k++) {
        memset(pi2, 0, cells * 4);
        rc = travpro_engine_push(e, bgr, w, h, w * 3, TRAVPRO_FORMAT_BGR8, pi2, d2, cells, &ready);
        CHECK(rc == TRAVPRO_OK && ready == 1, "push %d: %d, ready %d", k, rc, ready);
        CHECK(!memcmp(pi, pi2, cells * 4) && !memcmp(d, d2, cells * 4), "pushed maps differ");
    }
    rc = travpro_engine_push(e, rgb, w, h, w * 3, 9, pi2, d2, cells, &ready);
    CHECK(rc == TRAVPRO_ERR_ARGUMENT && ready == 0, "bad push: %d", rc);
    rc = travpro_engine_flush(e, pi2, d2, cells, &ready);
    CHECK(rc == TRAVPRO_OK && ready == 1 && !memcmp(d, d2, cells * 4), "flush: %d", rc);
    rc = travpro_engine_flush(e, pi2, d2, cells, &ready);
    CHECK(rc == TRAVPRO_OK && ready == 0, "empty flush: %d, ready %d", rc, ready);

    FILE *o = fopen(argv[6], "wb");
    CHECK(o != NULL, "opening %s", argv[6]);
    fwrite(pi, 4, cells, o);
    fwrite(d, 4, cells, o);
    fwrite(pis, 4, cells, o);
    fwrite(ds, 4, cells, o);
    fclose(o);
    travpro_engine_free(e);
    travpro_engine_free(NULL);
    free(rgb); free(bgr); free(rgba); free(pi); free(d); free(pi2); free(d2); free(pis); free(ds);
    printf("ok\n");
    return 0;
}
