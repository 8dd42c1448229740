// A small OpenIGTLink client written against the reference C++ library (libOpenIGTLink, 1.11 as Debian
// packages it), for echoguide's interoperability tests (tests/stream/test_igtl_cpp_interop.py).
//
// Every message is framed, CRC-checked and decoded by the library: igtl::MessageHeader for the header,
// igtl::ImageMessage / TransformMessage / StatusMessage / RTSTrackingDataMessage ->Unpack(1) for the
// bodies it knows (the library's own CRC check), and the library's crc64() for any other body. Each
// received message is printed on stdout as one JSON line; a last line {"summary": ...} gives the counts.
//
//   igtl_probe connect HOST PORT < SCRIPT     run SCRIPT's commands on one connection
//   igtl_probe decode FILE                    decode a captured byte stream (no network)
//
// Script commands, one per line (fields separated by blanks; "-" is an empty device name):
//   image DEVICE RAWFILE NX NY NZ SCALAR_TYPE COORD SX SY SZ  TX TY TZ  SX SY SZ  NX NY NZ  PX PY PZ
//         send an IMAGE: RAWFILE holds the voxels (i fastest, native byte order), SCALAR_TYPE the
//         OpenIGTLink code (3 uint8, 5 uint16 ...), COORD 1 RAS / 2 LPS, then the spacing, the three unit
//         axis vectors t, s, n and the image centre p (the wire matrix), then optionally the timestamp
//         in seconds (default: now)
//   query TYPE DEVICE      send a header-only query (GET_STATUS, GET_IMAGE and GET_TRANS with the
//                          library's classes, STT_TDATA / STP_TDATA likewise, any other type generic)
//   recv N TIMEOUT_MS [DIR]         receive N messages (IMAGE voxels written to DIR/image_K.raw)
//   until TYPE DEVICE TIMEOUT_MS    receive until a message of that type (and device, "-": any)
//   eof TIMEOUT_MS [DIR]            receive until the peer closes the connection
//
// The exit status is 0 when every command completed, 1 on a timeout or a missing message, 2 on bad use.

#include <cerrno>
#include <chrono>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <iomanip>
#include <iostream>
#include <sstream>
#include <string>
#include <vector>

#include "igtlClientSocket.h"
#include "igtlImageMessage.h"
#include "igtlMessageHeader.h"
#include "igtlOSUtil.h"
#include "igtlStatusMessage.h"
#include "igtlTimeStamp.h"
#include "igtlTrackingDataMessage.h"
#include "igtlTransformMessage.h"
#include "igtl_header.h"
#include "igtl_util.h"

namespace {

// A header-only message whose type name is chosen at run time (STT_TRANSFORM, GET_POSITION, ...).
class AnyQueryMessage : public igtl::HeaderOnlyMessageBase {
 public:
  typedef AnyQueryMessage Self;
  typedef igtl::HeaderOnlyMessageBase Superclass;
  typedef igtl::SmartPointer<Self> Pointer;
  typedef igtl::SmartPointer<const Self> ConstPointer;
  igtlTypeMacro(AnyQueryMessage, igtl::HeaderOnlyMessageBase);
  igtlNewMacro(AnyQueryMessage);
  void SetTypeName(const std::string& t) { this->m_DefaultBodyType = t; }

 protected:
  AnyQueryMessage() {}
  ~AnyQueryMessage() {}
};

std::string json_str(const std::string& s) {
  std::ostringstream o;
  o << '"';
  for (unsigned char c : s) {
    if (c == '"' || c == '\\') o << '\\' << c;
    else if (c < 0x20 || c >= 0x7f) o << "\\u" << std::hex << std::setw(4) << std::setfill('0') << int(c) << std::dec;
    else o << c;
  }
  o << '"';
  return o.str();
}

std::string json_matrix(igtl::Matrix4x4& m) {
  std::ostringstream o;
  o << std::setprecision(9) << '[';
  for (int r = 0; r < 4; ++r) {
    o << (r ? "," : "") << '[';
    for (int c = 0; c < 4; ++c) o << (c ? "," : "") << m[r][c];
    o << ']';
  }
  o << ']';
  return o.str();
}

uint64_t fnv1a(const unsigned char* p, size_t n) {
  uint64_t h = 1469598103934665603ULL;
  for (size_t i = 0; i < n; ++i) h = (h ^ p[i]) * 1099511628211ULL;
  return h;
}

uint64_t read_be64(const unsigned char* p) {
  uint64_t v = 0;
  for (int i = 0; i < 8; ++i) v = (v << 8) | p[i];
  return v;
}

// Where bytes come from: a socket (with a deadline) or a captured file.
struct Input {
  igtl::ClientSocket* socket = nullptr;
  std::ifstream* file = nullptr;
  bool eof = false;

  // Read exactly n bytes before deadline_ms (steady clock); false on timeout, close or short file.
  bool read(void* dst, size_t n, int64_t deadline_ms) {
    unsigned char* p = static_cast<unsigned char*>(dst);
    size_t got = 0;
    if (file) {
      file->read(reinterpret_cast<char*>(p), n);
      if (static_cast<size_t>(file->gcount()) != n) { eof = true; return false; }
      return true;
    }
    while (got < n) {
      int64_t now = std::chrono::duration_cast<std::chrono::milliseconds>(
          std::chrono::steady_clock::now().time_since_epoch()).count();
      if (now >= deadline_ms) return false;
      int chunk = static_cast<int>(std::min<size_t>(n - got, 1 << 20));
      int r = socket->Receive(p + got, chunk, 0);
      if (r == 0) { eof = true; return false; }  // closed by the peer (or an error)
      if (r < 0) continue;                        // receive timeout: try again until the deadline
      got += static_cast<size_t>(r);
    }
    return true;
  }
};

struct Counts {
  long sent = 0, received = 0, crc_failures = 0, unpack_failures = 0, images = 0, transforms = 0, statuses = 0;
};

int64_t now_ms() {
  return std::chrono::duration_cast<std::chrono::milliseconds>(
      std::chrono::steady_clock::now().time_since_epoch()).count();
}

// Receive one message: print it as a JSON line. Returns false on timeout / close; type and device out.
bool receive_one(Input& in, int64_t deadline_ms, const std::string& dump_dir, Counts& counts, std::string* type_out,
                 std::string* device_out) {
  igtl::MessageHeader::Pointer header = igtl::MessageHeader::New();
  header->InitPack();
  if (!in.read(header->GetPackPointer(), header->GetPackSize(), deadline_ms)) return false;
  unsigned char raw[IGTL_HEADER_SIZE];
  std::memcpy(raw, header->GetPackPointer(), IGTL_HEADER_SIZE);  // before Unpack converts it in place
  const uint16_t version = static_cast<uint16_t>((raw[0] << 8) | raw[1]);
  const uint64_t body_size = read_be64(raw + 42), crc_field = read_be64(raw + 50);
  header->Unpack();
  const std::string type = header->GetDeviceType(), device = header->GetDeviceName();
  igtlUint32 sec = 0, frac = 0;
  header->GetTimeStamp(&sec, &frac);
  if (body_size > (uint64_t(1) << 31)) {
    std::cout << "{\"type\":" << json_str(type) << ",\"error\":\"body too large for this probe\"}" << std::endl;
    return false;
  }
  std::ostringstream line;
  line << std::setprecision(17) << "{\"type\":" << json_str(type) << ",\"device\":" << json_str(device)
       << ",\"version\":" << version << ",\"body_size\":" << body_size << ",\"timestamp\":"
       << (sec + frac / 4294967296.0);
  bool crc_ok = false, unpack_ok = false;
  const bool typed = body_size > 0 && (type == "IMAGE" || type == "TRANSFORM" || type == "STATUS" ||
                                       type == "RTS_TDATA");
  if (typed) {
    igtl::MessageBase::Pointer msg;
    igtl::ImageMessage::Pointer img;
    igtl::TransformMessage::Pointer tr;
    igtl::StatusMessage::Pointer st;
    igtl::RTSTrackingDataMessage::Pointer rts;
    if (type == "IMAGE") msg = img = igtl::ImageMessage::New();
    else if (type == "TRANSFORM") msg = tr = igtl::TransformMessage::New();
    else if (type == "STATUS") msg = st = igtl::StatusMessage::New();
    else msg = rts = igtl::RTSTrackingDataMessage::New();
    msg->SetMessageHeader(header);
    msg->AllocatePack();
    if (!in.read(msg->GetPackBodyPointer(), msg->GetPackBodySize(), deadline_ms)) return false;
    crc_ok = crc64(static_cast<unsigned char*>(msg->GetPackBodyPointer()), msg->GetPackBodySize(), 0ULL) == crc_field;
    unpack_ok = (msg->Unpack(1) & igtl::MessageHeader::UNPACK_BODY) != 0;  // the library's own CRC check
    if (unpack_ok && img) {
      int size[3], svsize[3], svoffset[3];
      float spacing[3];
      igtl::Matrix4x4 m;
      img->GetDimensions(size);
      img->GetSpacing(spacing);
      img->GetSubVolume(svsize, svoffset);
      img->GetMatrix(m);
      const unsigned char* vox = static_cast<const unsigned char*>(img->GetScalarPointer());
      const size_t nbytes = static_cast<size_t>(img->GetSubVolumeImageSize());
      line << std::setprecision(9) << ",\"dims\":[" << size[0] << "," << size[1] << "," << size[2] << "]"
           << ",\"spacing\":[" << spacing[0] << "," << spacing[1] << "," << spacing[2] << "]"
           << ",\"subvolume\":[" << svsize[0] << "," << svsize[1] << "," << svsize[2] << "]"
           << ",\"offset\":[" << svoffset[0] << "," << svoffset[1] << "," << svoffset[2] << "]"
           << ",\"scalar_type\":" << img->GetScalarType() << ",\"components\":" << img->GetNumComponents()
           << ",\"endian\":" << img->GetEndian() << ",\"coordinate\":" << img->GetCoordinateSystem()
           << ",\"matrix\":" << json_matrix(m) << ",\"voxel_bytes\":" << nbytes
           << ",\"voxels_fnv1a\":\"" << std::hex << fnv1a(vox, nbytes) << std::dec << "\"";
      if (!dump_dir.empty()) {
        std::string path = dump_dir + "/image_" + std::to_string(counts.images) + ".raw";
        std::ofstream(path, std::ios::binary).write(reinterpret_cast<const char*>(vox), nbytes);
        line << ",\"voxels_file\":" << json_str(path);
      }
      counts.images++;
    } else if (unpack_ok && tr) {
      igtl::Matrix4x4 m;
      tr->GetMatrix(m);
      line << ",\"matrix\":" << json_matrix(m);
      counts.transforms++;
    } else if (unpack_ok && st) {
      line << ",\"code\":" << st->GetCode() << ",\"subcode\":" << st->GetSubCode()
           << ",\"error_name\":" << json_str(st->GetErrorName()) << ",\"status\":" << json_str(st->GetStatusString());
      counts.statuses++;
    } else if (unpack_ok && rts) {
      line << ",\"rts_status\":" << int(rts->GetStatus());
    }
  } else {  // a null body, a query reply (RTS_...), or a type this probe does not decode: CRC by the library
    std::vector<unsigned char> body(static_cast<size_t>(body_size));
    if (body_size && !in.read(body.data(), body.size(), deadline_ms)) return false;
    crc_ok = crc64(body.data(), body.size(), 0ULL) == crc_field;
    unpack_ok = crc_ok;
    line << ",\"null_body\":" << (body_size == 0 ? "true" : "false") << ",\"body_hex\":\"";
    for (size_t i = 0; i < body.size() && i < 64; ++i)
      line << std::hex << std::setw(2) << std::setfill('0') << int(body[i]) << std::dec;
    line << "\"";
  }
  if (!crc_ok) counts.crc_failures++;
  if (!unpack_ok) counts.unpack_failures++;
  counts.received++;
  line << ",\"crc_ok\":" << (crc_ok ? "true" : "false") << ",\"unpacked\":" << (unpack_ok ? "true" : "false") << "}";
  std::cout << line.str() << std::endl;
  if (type_out) *type_out = type;
  if (device_out) *device_out = device;
  return true;
}

std::string dev(const std::string& s) { return s == "-" ? "" : s; }

bool send_image(igtl::ClientSocket* sock, std::istringstream& args, Counts& counts) {
  std::string device, rawfile;
  int size[3], scalar, coord;
  float spacing[3], t[3], s[3], n[3], p[3];
  args >> device >> rawfile >> size[0] >> size[1] >> size[2] >> scalar >> coord >> spacing[0] >> spacing[1] >>
      spacing[2] >> t[0] >> t[1] >> t[2] >> s[0] >> s[1] >> s[2] >> n[0] >> n[1] >> n[2] >> p[0] >> p[1] >> p[2];
  if (!args) { std::cerr << "image: bad arguments" << std::endl; return false; }
  igtl::ImageMessage::Pointer img = igtl::ImageMessage::New();
  img->SetDimensions(size);
  img->SetSpacing(spacing);
  img->SetScalarType(scalar);
  img->SetEndian(igtl_is_little_endian() ? igtl::ImageMessage::ENDIAN_LITTLE : igtl::ImageMessage::ENDIAN_BIG);
  img->SetCoordinateSystem(coord);
  img->SetDeviceName(dev(device).c_str());
  img->SetSubVolume(size, std::vector<int>(3, 0).data());
  img->AllocateScalars();
  std::ifstream f(rawfile, std::ios::binary);
  f.read(static_cast<char*>(img->GetScalarPointer()), img->GetImageSize());
  if (f.gcount() != img->GetImageSize()) { std::cerr << "image: " << rawfile << " is too short" << std::endl; return false; }
  igtl::Matrix4x4 m;
  igtl::IdentityMatrix(m);
  for (int r = 0; r < 3; ++r) { m[r][0] = t[r]; m[r][1] = s[r]; m[r][2] = n[r]; m[r][3] = p[r]; }
  img->SetMatrix(m);
  double t_s = -1.0;  // optional last field: the timestamp in seconds (default: now)
  args >> t_s;
  igtl::TimeStamp::Pointer ts = igtl::TimeStamp::New();
  if (t_s >= 0.0) {
    const double whole = static_cast<double>(static_cast<igtlUint32>(t_s));
    img->SetTimeStamp(static_cast<igtlUint32>(whole), static_cast<igtlUint32>((t_s - whole) * 4294967296.0));
  } else {
    ts->GetTime();
    img->SetTimeStamp(ts);
  }
  img->Pack();
  if (!sock->Send(img->GetPackPointer(), img->GetPackSize())) { std::cerr << "image: send failed" << std::endl; return false; }
  counts.sent++;
  return true;
}

bool send_query(igtl::ClientSocket* sock, const std::string& type, const std::string& device, Counts& counts) {
  igtl::MessageBase::Pointer msg;
  if (type == "GET_STATUS") msg = igtl::GetStatusMessage::New();
  else if (type == "GET_IMAGE") msg = igtl::GetImageMessage::New();
  else if (type == "GET_TRANS") msg = igtl::GetTransformMessage::New();
  else if (type == "STT_TDATA") {
    igtl::StartTrackingDataMessage::Pointer stt = igtl::StartTrackingDataMessage::New();
    stt->SetResolution(40);
    stt->SetCoordinateName("RAS");
    msg = stt;
  } else if (type == "STP_TDATA") msg = igtl::StopTrackingDataMessage::New();
  else {
    AnyQueryMessage::Pointer q = AnyQueryMessage::New();
    q->SetTypeName(type);
    msg = q;
  }
  msg->SetDeviceName(device.c_str());
  msg->Pack();
  if (!sock->Send(msg->GetPackPointer(), msg->GetPackSize())) { std::cerr << "query: send failed" << std::endl; return false; }
  counts.sent++;
  return true;
}

void summary(const Counts& c, bool ok) {
  std::cout << "{\"summary\":{\"sent\":" << c.sent << ",\"received\":" << c.received << ",\"images\":" << c.images
            << ",\"transforms\":" << c.transforms << ",\"statuses\":" << c.statuses << ",\"crc_failures\":"
            << c.crc_failures << ",\"unpack_failures\":" << c.unpack_failures << ",\"ok\":" << (ok ? "true" : "false")
            << "}}" << std::endl;
}

}  // namespace

int main(int argc, char* argv[]) {
  Counts counts;
  if (argc == 3 && std::string(argv[1]) == "decode") {
    std::ifstream f(argv[2], std::ios::binary);
    if (!f) { std::cerr << "cannot open " << argv[2] << std::endl; return 2; }
    Input in;
    in.file = &f;
    while (receive_one(in, 0, "", counts, nullptr, nullptr)) {}
    const bool clean = in.eof && f.gcount() == 0;  // ended exactly at a message boundary
    summary(counts, clean);
    return clean ? 0 : 1;
  }
  if (argc != 4 || std::string(argv[1]) != "connect") {
    std::cerr << "usage: " << argv[0] << " connect HOST PORT < SCRIPT  |  " << argv[0] << " decode FILE" << std::endl;
    return 2;
  }
  igtl::ClientSocket::Pointer sock = igtl::ClientSocket::New();
  if (sock->ConnectToServer(argv[2], std::atoi(argv[3])) != 0) {
    std::cerr << "cannot connect to " << argv[2] << ":" << argv[3] << std::endl;
    return 1;
  }
  sock->SetReceiveTimeout(200);
  Input in;
  in.socket = sock;
  bool ok = true;
  std::string text;
  while (ok && std::getline(std::cin, text)) {
    std::istringstream args(text);
    std::string cmd;
    if (!(args >> cmd) || cmd[0] == '#') continue;
    if (cmd == "image") {
      ok = send_image(sock, args, counts);
    } else if (cmd == "query") {
      std::string type, device;
      args >> type >> device;
      ok = send_query(sock, type, dev(device), counts);
    } else if (cmd == "recv") {
      int n = 0, timeout = 0;
      std::string dir;
      args >> n >> timeout >> dir;
      const int64_t deadline = now_ms() + timeout;
      for (int i = 0; i < n && ok; ++i) ok = receive_one(in, deadline, dir, counts, nullptr, nullptr);
      if (!ok) std::cerr << "recv: timed out or closed" << std::endl;
    } else if (cmd == "until") {
      std::string type, device, got_type, got_device;
      int timeout = 0;
      args >> type >> device >> timeout;
      const int64_t deadline = now_ms() + timeout;
      for (;;) {
        if (!receive_one(in, deadline, "", counts, &got_type, &got_device)) {
          std::cerr << "until " << type << ": timed out or closed" << std::endl;
          ok = false;
          break;
        }
        if (got_type == type && (device == "-" || got_device == device)) break;
      }
    } else if (cmd == "eof") {
      int timeout = 0;
      std::string dir;
      args >> timeout >> dir;
      const int64_t deadline = now_ms() + timeout;
      while (receive_one(in, deadline, dir, counts, nullptr, nullptr)) {}
      if (!in.eof) { std::cerr << "eof: the peer did not close in time" << std::endl; ok = false; }
    } else {
      std::cerr << "unknown command " << cmd << std::endl;
      summary(counts, false);
      return 2;
    }
  }
  sock->CloseSocket();
  summary(counts, ok);
  return ok ? 0 : 1;
}
