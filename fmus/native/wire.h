/* The messages between a coflex FMU's binary in the host (loader.c, the client) and its
   worker process (worker.c), over one AF_UNIX stream socket per instance.

   Every message is a frame: a uint32 length of the body, then the body. A request's body
   starts with its uint32 operation, then the call's arguments; the worker answers each
   request with any number of LOG frames (the FMU's log messages, in order, while the call
   runs) and one REPLY frame: the call's int32 status, then what it returns. Numbers are in
   the machine's byte order (both ends run on one machine); a string is a uint32 length and
   its bytes (NO_STRING for a NULL pointer).

   Pipelined requests (the operation or'ed with PIPELINED: fmi2Set* calls) get no REPLY. The
   client keeps them and sends them in one write with the next request that it waits for;
   the worker runs them in order, keeps their log messages and sends those before anything
   else of that next request. The first of them that returns a status above fmi2Warning
   stops the worker from running any later request until it has told the client: the next
   request that waits for a reply is not run and returns fmi2Error (fmi2Fatal if the
   pipelined call's was), logged as "<call>: not run: the fmi2SetReal (value references
   ...) before it, sent without waiting for its status, returned fmi2Error (its message
   above)"; fmi2FreeInstance still frees, and logs the same. A pipelined fmi2Warning makes
   the next reply's status at least fmi2Warning.

   OP_DO_STEP carries the value references of the Real variables to read after the step
   (the ones the host read since its previous step); its reply carries, after the status,
   whether they were read (uint32: 1 only when the step returned fmi2OK or fmi2Warning and
   the read returned fmi2OK with no log message) and then their values. The client answers
   the host's fmi2GetReal of those references from them until its next call of any other
   kind but a get. */
#ifndef COFLEX_WIRE_H
#define COFLEX_WIRE_H

#include <errno.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <stdio.h>
#include <sys/types.h>

enum {
    OP_INSTANTIATE = 1, OP_FREE, OP_SET_DEBUG_LOGGING, OP_SETUP_EXPERIMENT, OP_ENTER_INITIALIZATION,
    OP_EXIT_INITIALIZATION, OP_TERMINATE, OP_RESET, OP_GET_REAL, OP_GET_INTEGER, OP_GET_BOOLEAN, OP_GET_STRING,
    OP_SET_REAL, OP_SET_INTEGER, OP_SET_BOOLEAN, OP_SET_STRING, OP_DO_STEP, OP_GET_STATE, OP_SET_STATE,
    OP_FREE_STATE, OP_STATE_SIZE, OP_SERIALIZE_STATE, OP_DESERIALIZE_STATE, OP_GET_REAL_STATUS,
    OP_GET_BOOLEAN_STATUS
};
enum { FRAME_LOG = 1, FRAME_REPLY = 2 };
#define PIPELINED 0x80000000u
#define NO_STRING UINT32_MAX
#define MAX_FRAME (1u << 30)

/* a growable message body; `failed` once memory ran out */
typedef struct {
    char *data;
    size_t size, capacity, read;
    int failed;
} Buffer;

static inline void buffer_reset(Buffer *b)
{
    b->size = 0;
    b->read = 0;
}

static inline void put(Buffer *b, const void *data, size_t size)
{
    if (b->failed) return;
    if (b->size + size > b->capacity) {
        size_t wanted = b->capacity ? 2 * b->capacity : 256;
        while (wanted < b->size + size) wanted *= 2;
        char *grown = realloc(b->data, wanted);
        if (grown == NULL) {
            b->failed = 1;
            return;
        }
        b->data = grown;
        b->capacity = wanted;
    }
    if (size) memcpy(b->data + b->size, data, size);
    b->size += size;
}

static inline void put_u32(Buffer *b, uint32_t v) { put(b, &v, sizeof v); }
static inline void put_i32(Buffer *b, int32_t v) { put(b, &v, sizeof v); }
static inline void put_u64(Buffer *b, uint64_t v) { put(b, &v, sizeof v); }
static inline void put_f64(Buffer *b, double v) { put(b, &v, sizeof v); }

static inline void put_string(Buffer *b, const char *s)
{
    if (s == NULL) {
        put_u32(b, NO_STRING);
        return;
    }
    size_t n = strlen(s);
    put_u32(b, (uint32_t)n);
    put(b, s, n);
}

/* reading: each getter returns 0, or -1 past the end (then `failed`) */
static inline int get(Buffer *b, void *out, size_t size)
{
    if (b->failed || b->size - b->read < size) {
        b->failed = 1;
        memset(out, 0, size);
        return -1;
    }
    memcpy(out, b->data + b->read, size);
    b->read += size;
    return 0;
}

static inline uint32_t get_u32(Buffer *b) { uint32_t v; get(b, &v, sizeof v); return v; }
static inline int32_t get_i32(Buffer *b) { int32_t v; get(b, &v, sizeof v); return v; }
static inline uint64_t get_u64(Buffer *b) { uint64_t v; get(b, &v, sizeof v); return v; }
static inline double get_f64(Buffer *b) { double v; get(b, &v, sizeof v); return v; }

/* a string as a new NUL-terminated copy (NULL for NO_STRING or on failure: see `failed`) */
static inline char *get_string(Buffer *b)
{
    uint32_t n = get_u32(b);
    if (n == NO_STRING || b->failed) return NULL;
    if (b->size - b->read < n) {
        b->failed = 1;
        return NULL;
    }
    char *s = malloc((size_t)n + 1);
    if (s == NULL) {
        b->failed = 1;
        return NULL;
    }
    memcpy(s, b->data + b->read, n);
    s[n] = '\0';
    b->read += n;
    return s;
}

/* whole writes and reads on a stream socket; no SIGPIPE when the other end is gone */
static inline int write_all(int fd, const char *data, size_t size)
{
    while (size > 0) {
        ssize_t n = send(fd, data, size, MSG_NOSIGNAL);
        if (n < 0 && errno == EINTR) continue;
        if (n <= 0) return -1;
        data += n;
        size -= (size_t)n;
    }
    return 0;
}

/* `body` as one frame */
static inline int send_frame(int fd, const Buffer *body)
{
    if (body->failed) return -1;
    uint32_t length = (uint32_t)body->size;
    /* one write for small frames: a step's calls are a few dozen bytes */
    char header_and_body[4096];
    if (body->size + sizeof length <= sizeof header_and_body) {
        memcpy(header_and_body, &length, sizeof length);
        if (body->size) memcpy(header_and_body + sizeof length, body->data, body->size);
        return write_all(fd, header_and_body, body->size + sizeof length);
    }
    if (write_all(fd, (const char *)&length, sizeof length) != 0) return -1;
    return write_all(fd, body->data, body->size);
}

/* what a socket delivered but no frame has taken yet: each recv takes all that is there */
typedef struct {
    char *data;
    size_t start, size, capacity;
} Inbox;

/* the next frame's body into `body` (reset first); -1 once the other end closed or on a
   malformed length */
static inline int receive_frame(int fd, Inbox *in, Buffer *body)
{
    buffer_reset(body);
    for (;;) {
        size_t available = in->size - in->start;
        uint32_t length = 0;
        if (available >= sizeof length) {
            memcpy(&length, in->data + in->start, sizeof length);
            if (length > MAX_FRAME) return -1;
            if (available >= sizeof length + length) {
                put(body, in->data + in->start + sizeof length, length);
                if (body->failed) return -1;
                in->start += sizeof length + length;
                return 0;
            }
        }
        if (in->start > 0) { /* the partial frame to the front */
            memmove(in->data, in->data + in->start, available);
            in->size = available;
            in->start = 0;
        }
        size_t wanted = available >= sizeof length ? sizeof length + length : 65536;
        if (wanted < 65536) wanted = 65536;
        if (wanted > in->capacity) {
            char *grown = realloc(in->data, wanted);
            if (grown == NULL) return -1;
            in->data = grown;
            in->capacity = wanted;
        }
        ssize_t n = recv(fd, in->data + in->size, in->capacity - in->size, 0);
        if (n < 0 && errno == EINTR) continue;
        if (n <= 0) return -1; /* 0: the other end closed */
        in->size += (size_t)n;
    }
}

/* `body` as a frame at the end of `out` (a batch written later with write_all) */
static inline void append_frame(Buffer *out, const Buffer *body)
{
    if (body->failed) {
        out->failed = 1;
        return;
    }
    put_u32(out, (uint32_t)body->size);
    put(out, body->data, body->size);
}

/* The folder an fmi2Instantiate resource URI names (file:///p, file://localhost/p, file:/p
   or a plain path, %XX decoded), malloc'ed; NULL when out of memory. The loader and the worker
   both read it. */
static inline char *resources_path(const char *uri)
{
    const char *path = uri;
    if (strncmp(path, "file://localhost/", 17) == 0) path += 16;
    else if (strncmp(path, "file:///", 8) == 0) path += 7;
    else if (strncmp(path, "file:/", 6) == 0) path += 5;
    char *result = malloc(strlen(path) + 1), *out = result;
    if (result == NULL) return NULL;
    for (const char *p = path; *p; p++) {
        unsigned value;
        if (p[0] == '%' && sscanf(p + 1, "%2x", &value) == 1) {
            *out++ = (char)value;
            p += 2;
        } else {
            *out++ = *p;
        }
    }
    *out = '\0';
    return result;
}

#endif
