// A small strict JSON reader for the golden-vector manifest, test code only.
//
// Numbers keep their source text, so u64 stream ids compare exactly instead of going through a
// double (the manifest says so). It must never be used on untrusted input outside the tests.
#pragma once

#include <cctype>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <sstream>
#include <stdexcept>
#include <string>
#include <utility>
#include <vector>

namespace facecap_test {

struct Json {
  enum class Kind { null, boolean, number, string, array, object };
  Kind kind = Kind::null;
  bool boolean = false;
  bool is_float = false;  // a number written with '.', 'e' or 'E'
  std::string text;       // number text or string value
  std::vector<Json> items;
  std::vector<std::pair<std::string, Json>> members;

  const Json* find(const std::string& key) const {
    for (const auto& m : members)
      if (m.first == key) return &m.second;
    return nullptr;
  }
  const Json& at(const std::string& key) const {
    if (const Json* j = find(key)) return *j;
    throw std::runtime_error("manifest: missing key '" + key + "'");
  }
  std::uint64_t u64() const { return std::stoull(text); }
  std::int64_t i64() const { return std::stoll(text); }
  double number() const { return std::strtod(text.c_str(), nullptr); }

  static Json null_value() { return Json{}; }
  static Json of_bool(bool b) { Json j; j.kind = Kind::boolean; j.boolean = b; return j; }
  static Json of_int(std::int64_t v) { Json j; j.kind = Kind::number; j.text = std::to_string(v); return j; }
  static Json of_uint(std::uint64_t v) { Json j; j.kind = Kind::number; j.text = std::to_string(v); return j; }
  static Json of_double(double v) {
    Json j;
    j.kind = Kind::number;
    j.is_float = true;
    char buf[40];
    std::snprintf(buf, sizeof buf, "%.17g", v);
    j.text = buf;
    return j;
  }
  static Json of_string(std::string s) { Json j; j.kind = Kind::string; j.text = std::move(s); return j; }
  static Json array() { Json j; j.kind = Kind::array; return j; }
  static Json object() { Json j; j.kind = Kind::object; return j; }
  Json& add(std::string key, Json value) { members.emplace_back(std::move(key), std::move(value)); return *this; }
  Json& push(Json value) { items.push_back(std::move(value)); return *this; }
};

class JsonParser {
 public:
  explicit JsonParser(std::string text) : s_(std::move(text)) {}

  Json parse() {
    Json j = value();
    ws();
    if (i_ != s_.size()) error("trailing characters");
    return j;
  }

 private:
  std::string s_;
  std::size_t i_ = 0;

  [[noreturn]] void error(const std::string& what) {
    throw std::runtime_error("manifest.json: " + what + " at offset " + std::to_string(i_));
  }
  void ws() {
    while (i_ < s_.size() && (s_[i_] == ' ' || s_[i_] == '\n' || s_[i_] == '\r' || s_[i_] == '\t')) ++i_;
  }
  bool eat(const char* word) {
    std::size_t n = std::char_traits<char>::length(word);
    if (s_.compare(i_, n, word) != 0) return false;
    i_ += n;
    return true;
  }
  Json value() {
    ws();
    if (i_ >= s_.size()) error("unexpected end");
    const char c = s_[i_];
    if (c == '{') return object();
    if (c == '[') return array();
    if (c == '"') return Json::of_string(string());
    if (eat("true")) return Json::of_bool(true);
    if (eat("false")) return Json::of_bool(false);
    if (eat("null")) return Json::null_value();
    return number();
  }
  Json object() {
    Json j = Json::object();
    ++i_;
    ws();
    if (i_ < s_.size() && s_[i_] == '}') { ++i_; return j; }
    for (;;) {
      ws();
      if (i_ >= s_.size() || s_[i_] != '"') error("expected a key");
      std::string key = string();
      ws();
      if (i_ >= s_.size() || s_[i_] != ':') error("expected ':'");
      ++i_;
      j.add(std::move(key), value());
      ws();
      if (i_ < s_.size() && s_[i_] == ',') { ++i_; continue; }
      if (i_ < s_.size() && s_[i_] == '}') { ++i_; return j; }
      error("expected ',' or '}'");
    }
  }
  Json array() {
    Json j = Json::array();
    ++i_;
    ws();
    if (i_ < s_.size() && s_[i_] == ']') { ++i_; return j; }
    for (;;) {
      j.push(value());
      ws();
      if (i_ < s_.size() && s_[i_] == ',') { ++i_; continue; }
      if (i_ < s_.size() && s_[i_] == ']') { ++i_; return j; }
      error("expected ',' or ']'");
    }
  }
  Json number() {
    const std::size_t start = i_;
    Json j;
    j.kind = Json::Kind::number;
    if (i_ < s_.size() && s_[i_] == '-') ++i_;
    while (i_ < s_.size() && (std::isdigit(static_cast<unsigned char>(s_[i_])) || s_[i_] == '.' || s_[i_] == 'e' ||
                              s_[i_] == 'E' || s_[i_] == '+' || s_[i_] == '-')) {
      if (s_[i_] == '.' || s_[i_] == 'e' || s_[i_] == 'E') j.is_float = true;
      ++i_;
    }
    if (i_ == start) error("unexpected character");
    j.text = s_.substr(start, i_ - start);
    return j;
  }
  unsigned hex4() {
    if (s_.size() - i_ < 4) error("short \\u escape");
    unsigned v = 0;
    for (int k = 0; k < 4; ++k) {
      const char c = s_[i_++];
      v <<= 4;
      if (c >= '0' && c <= '9') v |= static_cast<unsigned>(c - '0');
      else if (c >= 'a' && c <= 'f') v |= static_cast<unsigned>(c - 'a' + 10);
      else if (c >= 'A' && c <= 'F') v |= static_cast<unsigned>(c - 'A' + 10);
      else error("bad \\u escape");
    }
    return v;
  }
  static void utf8(std::string& out, unsigned cp) {
    if (cp < 0x80) out += static_cast<char>(cp);
    else if (cp < 0x800) { out += static_cast<char>(0xc0 | (cp >> 6)); out += static_cast<char>(0x80 | (cp & 0x3f)); }
    else if (cp < 0x10000) {
      out += static_cast<char>(0xe0 | (cp >> 12));
      out += static_cast<char>(0x80 | ((cp >> 6) & 0x3f));
      out += static_cast<char>(0x80 | (cp & 0x3f));
    } else {
      out += static_cast<char>(0xf0 | (cp >> 18));
      out += static_cast<char>(0x80 | ((cp >> 12) & 0x3f));
      out += static_cast<char>(0x80 | ((cp >> 6) & 0x3f));
      out += static_cast<char>(0x80 | (cp & 0x3f));
    }
  }
  std::string string() {
    ++i_;  // opening quote
    std::string out;
    while (i_ < s_.size() && s_[i_] != '"') {
      char c = s_[i_++];
      if (c != '\\') { out += c; continue; }
      if (i_ >= s_.size()) error("unterminated escape");
      c = s_[i_++];
      switch (c) {
        case '"': out += '"'; break;
        case '\\': out += '\\'; break;
        case '/': out += '/'; break;
        case 'b': out += '\b'; break;
        case 'f': out += '\f'; break;
        case 'n': out += '\n'; break;
        case 'r': out += '\r'; break;
        case 't': out += '\t'; break;
        case 'u': {
          unsigned cp = hex4();
          if (cp >= 0xd800 && cp < 0xdc00 && s_.compare(i_, 2, "\\u") == 0) {
            i_ += 2;
            const unsigned low = hex4();
            cp = 0x10000 + ((cp - 0xd800) << 10) + (low - 0xdc00);
          }
          utf8(out, cp);
          break;
        }
        default: error("bad escape");
      }
    }
    if (i_ >= s_.size()) error("unterminated string");
    ++i_;
    return out;
  }
};

inline std::string read_file(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) throw std::runtime_error(path + ": cannot open");
  std::ostringstream ss;
  ss << in.rdbuf();
  return ss.str();
}

inline Json parse_json_file(const std::string& path) { return JsonParser(read_file(path)).parse(); }

}  // namespace facecap_test
